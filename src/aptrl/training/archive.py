"""A stopped run folder as one portable file (``aptrl pack`` / ``aptrl unpack``).

A run of hours outlives the machine it started on when that machine is lent for a session,
a cluster job's scratch space, or a laptop's lid. The folder itself moves with ``tar``, but
most of it is checkpoint history: ``aptrl resume`` and ``aptrl fork`` need only

* the run's logs, test episodes and figures (everything outside ``checkpoints/`` except
  ``workers.json``, which names processes of the old machine),
* the newest state that passes its checks, the states kept with ``checkpoint_keep`` (fork
  points), and
* the replay-buffer segments those states read (their last ``buffer_size`` transitions,
  :meth:`.Checkpointer.needed_segments`).

:func:`pack` writes exactly that as an xz-compressed tar with the run's folder name at its
top and a manifest (``ARCHIVE.json``: source, states, interactions, and any state it had to
leave out, with the reason), after checking every checkpoint file it takes against its
recorded size and SHA-256; the archive appears under its name only once complete. xz also
removes most of the buffer's redundancy (each transition's next observation is the next
one's observation): a fin-ray buffer segment packs to about half its size.

:func:`unpack` refuses to overwrite a folder and any member that is not a plain file or
folder inside the run's own folder, extracts into a hidden temporary folder, reads every
packed state back through :class:`.Checkpointer` (the checks a resume makes), and only then
renames it into place: a damaged archive or an interrupted unpack leaves nothing that a
later resume could mistake for the run.

``pack(..., kept_only=True)`` (``aptrl pack --kept-only``) takes the kept states alone: a
finished run that later runs fork from (a GSLF run's state before its switch) moves without
its newer states and segments. Its end is not in the archive, so :func:`refuse_kept_only`
stops ``aptrl resume`` of it (it would train again from the kept state over logs that
record the end); ``aptrl fork`` from a kept state works as on the original.

A running run is refused: stop it first (SIGINT or SIGTERM writes a final checkpoint, so no
transition is lost); a run killed without one (``aptrl status``: lost) packs from its newest
checkpoint, as a resume would.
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

from aptrl.processes import live_learner
from aptrl.training.checkpointer import Checkpointer, CheckpointError

ARCHIVE_FORMAT = 1
"""Version of the archive layout (``aptrl_archive`` in the manifest)."""
MANIFEST = "ARCHIVE.json"
"""Name of the manifest at the top of the run folder inside an archive."""
LEFT_BEHIND = ("workers.json",)
"""Files of a run folder that describe the old machine's processes and stay behind."""
_ARCHIVE_ERRORS = (tarfile.TarError, lzma.LZMAError, EOFError, OSError, KeyError)


def _meta(state: Path) -> dict[str, Any] | None:
    try:
        return dict(json.loads((state / "meta.json").read_text()))
    except (OSError, ValueError, TypeError):
        return None


def _capacity(run: Path) -> int:
    """The run's replay capacity (``buffer_size`` in config.json; unbounded if it names none)."""
    try:
        return int(json.loads((run / "config.json").read_text())["config"]["buffer_size"])
    except (OSError, ValueError, KeyError, TypeError):
        return 1 << 62


def _end_interactions(run: Path) -> int | None:
    """The interactions a stopped run reached (its status.json; None if it records none)."""
    try:
        return int(json.loads((run / "status.json").read_text())["interactions"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _still_running(run: Path) -> str | None:
    """Why ``run`` must not be packed now (its learner is alive on this machine), or None."""
    pid = live_learner(run)
    if pid is None:
        return None
    return (f"{run} is running (learner pid {pid}); stop it first (kill -INT {pid} writes a final "
            "checkpoint), then pack it")


def resumable_states(checkpoints: Path, capacity: int, kept_only: bool = False) -> tuple[list[Path], list[str]]:
    """``(states, skipped)``: the newest state that passes its checks, then every kept one
    (fork points) that does (with ``kept_only``, the kept ones alone, newest first); and why
    each state that would have been taken was not. Raises :class:`CheckpointError` naming
    each failure when no state passes."""
    checkpointer = Checkpointer(checkpoints, capacity)
    skipped: list[str] = []
    newest: Path | None = None
    kept: list[Path] = []
    for state in checkpointer.states():
        meta = _meta(state)
        if meta is None:  # it may have been a kept one: say so in either mode
            skipped.append(f"{state / 'meta.json'} is missing, truncated or corrupt")
            continue
        if (newest is not None or kept_only) and not meta.get("kept"):
            continue
        try:
            checkpointer.verify(state)
        except CheckpointError as exc:
            skipped.append(f"{state.name}{' (kept)' if meta.get('kept') else ''} at "
                           f"{meta.get('interactions', '?')} interactions: {exc}")
            continue
        if newest is None:
            newest = state
        else:
            kept.append(state)
    if newest is None:
        what = "kept checkpoint (--checkpoint-keep)" if kept_only else "checkpoint"
        n = len(checkpointer.states())
        why = ("no state directory" if not n else f"none of its {n} states is kept" if kept_only else "")
        raise CheckpointError(f"no usable {what} in {checkpoints}"
                              + (": " + "; ".join(skipped) if skipped else f" ({why})"))
    return [newest, *kept], skipped


def _own_manifest(run: Path) -> dict[str, Any]:
    """The manifest a run folder kept from the archive it was unpacked from ({} if none)."""
    try:
        found = json.loads((run / MANIFEST).read_text())
    except (OSError, ValueError):
        return {}
    return found if isinstance(found, dict) else {}


def refuse_kept_only(run: str | Path) -> None:
    """ValueError if ``run`` was unpacked from a ``--kept-only`` archive: it holds the kept
    states, not the end its logs record, and resuming would train again from a kept state."""
    manifest = _own_manifest(Path(run))
    if manifest.get("kept_only"):
        at = ", ".join(map(str, manifest.get("kept_interactions") or [manifest.get("interactions")]))
        raise ValueError(f"{run} was packed with --kept-only: it holds its kept checkpoint states (at {at} "
                         f"interactions), not its end ({manifest.get('end_interactions', '?')} interactions), so "
                         "it cannot be resumed; fork from a kept state (aptrl fork RUN --state state-N --out NEW), "
                         "or pack and unpack the whole run to resume it")


def pack(run_dir: str | Path, out: str | Path | None = None, preset: int = 6, kept_only: bool = False) -> Path:
    """Write ``run_dir`` (stopped) as ``out`` (default ``RUN_DIR.tar.xz`` beside it): its logs and
    episodes, its newest good checkpoint state, its kept states and the buffer segments they
    read. A run without checkpoints packs its logs alone (a resume then starts it again).
    With ``kept_only`` only the kept states and their segments (for forks; see the module);
    a run unpacked from such an archive packs so again."""
    run = Path(run_dir).resolve()
    if not (run / "config.json").is_file():
        raise FileNotFoundError(f"{run} is not a run folder (no config.json)")
    reason = _still_running(run)
    if reason:
        raise ValueError(reason)
    out = Path(out) if out is not None else run.with_name(run.name + ".tar.xz")
    if out.resolve().is_relative_to(run):
        raise ValueError(f"the archive {out} must not lie inside the run folder {run}")
    if out.is_dir():
        raise ValueError(f"the archive {out} is a folder; give a file name (RUN.tar.xz)")
    checkpoints = run / "checkpoints"
    earlier = _own_manifest(run)
    kept_only = kept_only or bool(earlier.get("kept_only"))
    has_states = checkpoints.is_dir() and any(checkpoints.glob("state-[0-9]*"))
    if kept_only and not has_states:
        raise ValueError(f"{run} has no checkpoint states, so none kept: --kept-only has nothing to pack")
    states: list[Path] = []
    skipped: list[str] = []
    segments: list[str] = []
    if has_states:
        checkpointer = Checkpointer(checkpoints, _capacity(run))
        try:
            states, skipped = resumable_states(checkpoints, checkpointer.capacity, kept_only)
        except CheckpointError as exc:
            if not kept_only:
                raise
            raise ValueError(f"{run}: --kept-only has nothing to pack ({exc}); pack the whole run") from exc
        names: set[str] = set()
        for state in states:
            names.update(seg["name"] for seg in checkpointer.needed_segments(_meta(state) or {}))
        segments = sorted(names)
    metas = [_meta(s) or {} for s in states]
    manifest = {
        "aptrl_archive": ARCHIVE_FORMAT,
        "run": run.name,
        "source": str(run),
        "packed": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "states": [s.name for s in states],
        "interactions": int(metas[0].get("interactions", 0)) if metas else None,
        "kept_interactions": [int(m.get("interactions", 0)) for m in (metas if kept_only else metas[1:])],
        "kept_only": kept_only,
        "end_interactions": _end_interactions(run),  # status.json travels, so this stays true
        "segments": len(segments),
        "skipped": skipped,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    try:
        with tarfile.open(tmp, "w:xz", preset=preset) as tar:
            for path in sorted(run.rglob("*")):
                rel = path.relative_to(run)
                if rel.parts[0] == "checkpoints" or (len(rel.parts) == 1 and rel.name in (*LEFT_BEHIND, MANIFEST)):
                    continue
                if path.is_file() and not path.is_symlink():  # links would not unpack (see unpack)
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
    except BaseException as exc:  # a half-written archive never stays, under either name
        tmp.unlink(missing_ok=True)
        if isinstance(exc, _ARCHIVE_ERRORS):
            raise ValueError(f"cannot write the archive {out}: {exc}") from exc
        raise
    return out


def read_manifest(archive: str | Path) -> dict[str, Any]:
    """The manifest of an archive written by :func:`pack` (ValueError if it is not one)."""
    try:
        manifest = _read_manifest(archive)
    except _ARCHIVE_ERRORS as exc:
        raise ValueError(f"{archive} is not a readable packed run ({exc})") from exc
    if manifest.get("aptrl_archive") != ARCHIVE_FORMAT or not isinstance(manifest.get("run"), str) \
            or not isinstance(manifest.get("states"), list):
        raise ValueError(f"{archive} has a manifest of another kind or version (aptrl_archive "
                         f"{manifest.get('aptrl_archive')!r}; this version reads {ARCHIVE_FORMAT})")
    return manifest


def _read_manifest(archive: str | Path) -> dict[str, Any]:
    with tarfile.open(archive, "r:*") as tar:
        tops = {Path(m.name).parts[0] for m in tar.getmembers() if Path(m.name).parts}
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
    """Extract ``archive`` into ``into/RUN_NAME`` (which must not exist), check every packed
    checkpoint state, and only then put the folder in place; returns it, ready for ``aptrl
    resume`` or ``aptrl fork``."""
    archive = Path(archive)
    if not archive.is_file():
        raise FileNotFoundError(f"no archive {archive}")
    manifest = read_manifest(archive)
    name = manifest["run"]
    into = Path(into)
    run = into / name
    if run.exists():
        raise FileExistsError(f"{run} exists; unpack into another folder, or move it away first")
    into.mkdir(parents=True, exist_ok=True)
    staging = into / f".{name}.unpacking"
    shutil.rmtree(staging, ignore_errors=True)  # left by an unpack that was killed
    try:
        _extract(archive, staging, name)
        folder = staging / name
        checkpointer = Checkpointer(folder / "checkpoints", _capacity(folder))
        for state in manifest["states"]:  # the checks a resume or fork makes, now rather than later
            checkpointer.load(state)
        folder.rename(run)
    except BaseException as exc:
        shutil.rmtree(staging, ignore_errors=True)
        if isinstance(exc, (*_ARCHIVE_ERRORS, CheckpointError)):
            raise ValueError(f"{archive} is damaged, nothing unpacked: {exc}") from exc
        raise
    shutil.rmtree(staging, ignore_errors=True)
    return run


def _extract(archive: Path, into: Path, name: str) -> None:
    with tarfile.open(archive, "r:*") as tar:
        for member in tar.getmembers():  # what pack writes, and nothing that could leave the folder
            parts = Path(member.name).parts
            if (not parts or Path(member.name).is_absolute() or ".." in parts or parts[0] != name
                    or not (member.isfile() or member.isdir())):
                raise ValueError(f"{archive} is not a packed run: it holds {member.name!r}"
                                 + ("" if member.isfile() or member.isdir() else " (a link or special file)"))
        into.mkdir(parents=True)
        if hasattr(tarfile, "data_filter"):  # Python >= 3.10.12 / 3.11.4
            tar.extractall(into, filter="data")
        else:  # pragma: no cover - the members were checked above
            tar.extractall(into)
