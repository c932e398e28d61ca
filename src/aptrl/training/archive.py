"""A stopped run folder as one portable file (``aptrl pack`` / ``aptrl unpack``).

A run of hours outlives the machine it started on when that machine is lent for a session,
a cluster job's scratch space, or a laptop's lid. The folder itself moves with ``tar``, but
most of it is checkpoint history: ``aptrl resume`` and ``aptrl fork`` need only

* the run's logs, test episodes and figures (everything outside ``checkpoints/`` except
  ``workers.json``, which names processes of the old machine),
* the newest state that passes its checks, the states kept with ``checkpoint_keep`` (fork
  points), and
* the replay-buffer segments those states list (:mod:`.checkpointer`).

:func:`pack` writes exactly that as an xz-compressed tar with the run's folder name at its
top and a manifest (``ARCHIVE.json``: source, states, interactions), after checking every
checkpoint file it takes against its recorded size and SHA-256. xz also removes most of the
buffer's redundancy (each transition's next observation is the next one's observation):
a fin-ray buffer packs to about half its size. :func:`unpack` refuses to overwrite a folder,
extracts with the tar ``data`` filter (no absolute paths, links out of the folder or device
files), and reads the newest state back through :class:`.Checkpointer`, so a damaged archive
fails at once, with the file named, rather than at resume.

A running run is refused: stop it first (SIGINT or SIGTERM writes a final checkpoint, so no
transition is lost); a run killed without one (``aptrl status``: lost) packs from its newest
checkpoint, like a resume.
"""

from __future__ import annotations

import io
import json
import lzma
import os
import shutil
import tarfile
import time
from pathlib import Path
from typing import Any

from aptrl.machine import boot_id
from aptrl.processes import alive as pid_alive
from aptrl.training.checkpointer import Checkpointer, CheckpointError

MANIFEST = "ARCHIVE.json"
"""Name of the manifest at the top of the run folder inside an archive."""
LEFT_BEHIND = ("workers.json",)
"""Files of a run folder that describe the old machine's processes and stay behind."""


def _meta(state: Path) -> dict[str, Any] | None:
    try:
        return json.loads((state / "meta.json").read_text())
    except (OSError, ValueError):
        return None


def _still_running(run: Path) -> str | None:
    """Why ``run`` must not be packed now (its learner is alive on this machine), or None."""
    try:
        status = json.loads((run / "status.json").read_text())
    except (OSError, ValueError):
        return None
    if status.get("state") != "running":
        return None
    pid, boot = status.get("pid"), status.get("boot_id")
    if pid is not None and boot is not None and boot == boot_id() and pid_alive(int(pid)):
        return (f"{run} is running (learner pid {pid}); stop it first (kill -INT {pid} writes a final "
                "checkpoint), then pack it")
    return None


def resumable_states(checkpoints: Path) -> list[Path]:
    """The states a moved run needs: the newest one that passes its checks, then every kept
    one (fork points) that does; raises :class:`CheckpointError` naming each failure when no
    state passes."""
    errors: list[str] = []
    newest: Path | None = None
    kept: list[Path] = []
    buffer = checkpoints / "buffer"
    for state in sorted(checkpoints.glob("state-[0-9]*"), reverse=True):
        meta = _meta(state)
        if meta is None:
            errors.append(f"{state / 'meta.json'} is missing or unreadable")
            continue
        if newest is not None and not meta.get("kept"):
            continue
        try:
            for name, info in meta["files"].items():
                Checkpointer._check(state / name, info)
            for seg in meta["segments"]:
                Checkpointer._check(buffer / seg["name"], seg)
        except (CheckpointError, KeyError) as exc:
            errors.append(str(exc))
            continue
        if newest is None:
            newest = state
        else:
            kept.append(state)
    if newest is None:
        raise CheckpointError(f"no usable checkpoint in {checkpoints}"
                              + (": " + "; ".join(errors) if errors else " (no state directory)"))
    return [newest, *kept]


def pack(run_dir: str | Path, out: str | Path | None = None, preset: int = 6) -> Path:
    """Write ``run_dir`` (stopped) as ``out`` (default ``RUN_DIR.tar.xz`` beside it): its logs and
    episodes, its newest good checkpoint state, its kept states and their buffer segments.
    A run without checkpoints packs its logs alone (a resume then starts it again)."""
    run = Path(run_dir).resolve()
    if not (run / "config.json").is_file():
        raise FileNotFoundError(f"{run} is not a run folder (no config.json)")
    reason = _still_running(run)
    if reason:
        raise ValueError(reason)
    out = Path(out) if out is not None else run.with_name(run.name + ".tar.xz")
    if out.resolve().is_relative_to(run):
        raise ValueError(f"the archive {out} must not lie inside the run folder {run}")
    checkpoints = run / "checkpoints"
    states: list[Path] = []
    segments: list[str] = []
    if checkpoints.is_dir() and any(checkpoints.glob("state-[0-9]*")):
        states = resumable_states(checkpoints)
        names: set[str] = set()
        for state in states:
            names.update(seg["name"] for seg in _meta(state)["segments"])  # type: ignore[index]
        segments = sorted(names)
    newest = _meta(states[0]) if states else None
    manifest = {
        "aptrl_archive": 1,
        "run": run.name,
        "source": str(run),
        "packed": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "states": [s.name for s in states],
        "interactions": int(newest["interactions"]) if newest else None,
        "kept_interactions": [int(_meta(s)["interactions"]) for s in states[1:]],  # type: ignore[index]
        "segments": len(segments),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with tarfile.open(tmp, "w:xz", preset=preset) as tar:
        for path in sorted(run.rglob("*")):
            rel = path.relative_to(run)
            if rel.parts[0] == "checkpoints" or (len(rel.parts) == 1 and rel.name in LEFT_BEHIND):
                continue
            if path.is_file():
                tar.add(path, arcname=str(Path(run.name) / rel), recursive=False)
        for state in states:
            tar.add(state, arcname=str(Path(run.name) / "checkpoints" / state.name))
        for name in segments:
            tar.add(checkpoints / "buffer" / name, arcname=str(Path(run.name) / "checkpoints" / "buffer" / name))
        data = (json.dumps(manifest, indent=1) + "\n").encode()
        info = tarfile.TarInfo(str(Path(run.name) / MANIFEST))
        info.size, info.mtime = len(data), int(time.time())
        tar.addfile(info, io.BytesIO(data))
    os.replace(tmp, out)
    return out


def read_manifest(archive: str | Path) -> dict[str, Any]:
    """The manifest of an archive written by :func:`pack` (ValueError if it has none)."""
    try:
        return _read_manifest(archive)
    except (tarfile.TarError, lzma.LZMAError, EOFError, OSError) as exc:
        raise ValueError(f"{archive} is not a readable packed run ({exc})") from exc


def _read_manifest(archive: str | Path) -> dict[str, Any]:
    with tarfile.open(archive, "r:*") as tar:
        tops = {Path(m.name).parts[0] for m in tar.getmembers() if m.name}
        if len(tops) != 1:
            raise ValueError(f"{archive} is not a packed run: it has {len(tops)} top-level entries, not one folder")
        try:
            member = tar.extractfile(f"{tops.pop()}/{MANIFEST}")
        except KeyError:
            member = None
        if member is None:
            raise ValueError(f"{archive} is not a packed run: it has no {MANIFEST}")
        return dict(json.loads(member.read()))


def unpack(archive: str | Path, into: str | Path = ".") -> Path:
    """Extract ``archive`` into ``into/RUN_NAME`` (which must not exist) and check its newest
    checkpoint state; returns the run folder, ready for ``aptrl resume`` or ``aptrl fork``."""
    archive = Path(archive)
    if not archive.is_file():
        raise FileNotFoundError(f"no archive {archive}")
    manifest = read_manifest(archive)
    into = Path(into)
    run = into / manifest["run"]
    if run.exists():
        raise FileExistsError(f"{run} exists; unpack into another folder, or move it away first")
    into.mkdir(parents=True, exist_ok=True)
    try:
        _extract(archive, into, manifest["run"])
        if manifest["states"]:
            # the same checks a resume makes (sizes, SHA-256, readable state), now rather than later
            Checkpointer(run / "checkpoints", capacity=1 << 62).load(manifest["states"][0])
    except (tarfile.TarError, lzma.LZMAError, EOFError, CheckpointError) as exc:
        shutil.rmtree(run, ignore_errors=True)  # ours: it did not exist before
        raise ValueError(f"{archive} is damaged, nothing unpacked: {exc}") from exc
    return run


def _extract(archive: Path, into: Path, name: str) -> None:
    with tarfile.open(archive, "r:*") as tar:
        for member in tar.getmembers():  # what pack writes, and nothing that could leave the folder
            parts = Path(member.name).parts
            if (Path(member.name).is_absolute() or ".." in parts or parts[0] != name
                    or not (member.isfile() or member.isdir())):
                raise ValueError(f"{archive} is not a packed run: it holds {member.name!r}")
        if hasattr(tarfile, "data_filter"):  # Python >= 3.10.12 / 3.11.4
            tar.extractall(into, filter="data")
        else:  # pragma: no cover - the members were checked above
            tar.extractall(into)
