"""Start a learner's actor from trained weights: a policy file or a run folder's best policy.

A run that fine-tunes from a known controller (a policy of an earlier run, or a behaviour clone
of a sinusoidal actuation written by :func:`aptrl.policy.write_policy`) starts its actor there;
its critics, temperature and optimisers start fresh, as in a new run. This is not the paper's
protocol (its runs start from random weights), so results of such runs are reported apart.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

_FAMILY = {"sac": "sac", "td3": "deterministic", "ddpg": "deterministic"}
"""Actor architectures: TD3 and DDPG share the deterministic actor, SAC has its own."""


def start_actor_from(agent: Any, path: str | Path) -> dict[str, Any]:
    """Load the actor weights of ``path`` (a policy file, or a run folder: its
    ``policies/best.pt``) into ``agent``'s actor and any target actor; return the file's
    content. A policy of another architecture (algorithm family, observation or action size,
    hidden widths) is refused with a :class:`ValueError` that names the difference."""
    from aptrl.policy import policy_path, read_policy_file  # aptrl.policy imports aptrl.agents

    try:
        file = policy_path(path, "best")
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"agent.init_actor: {exc}") from exc
    content = read_policy_file(file)
    spec = agent.actor_spec()
    theirs = {"algorithm": _FAMILY.get(str(content["algo"]), str(content["algo"])),
              "obs_dim": int(content["obs_dim"]), "act_dim": int(content["act_dim"]),
              "hidden": tuple(int(h) for h in content["hidden"])}
    ours = {"algorithm": _FAMILY[spec.algo], "obs_dim": spec.obs_dim, "act_dim": spec.act_dim,
            "hidden": tuple(spec.hidden)}
    differ = [f"{k} {theirs[k]!r} (the learner's: {ours[k]!r})" for k in ours if theirs[k] != ours[k]]
    if differ:
        raise ValueError(f"agent.init_actor {file}: an actor of another architecture: {', '.join(differ)}")
    flat = content["weights"].to(torch.float32)
    for actor in [agent.actor] + ([agent.actor_target] if hasattr(agent, "actor_target") else []):
        try:
            actor.load_flat_weights(flat)  # copies, so each parameter keeps the learner's device
        except ValueError as exc:
            raise ValueError(f"agent.init_actor {file}: {exc}") from exc
    return content
