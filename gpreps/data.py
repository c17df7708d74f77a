"""Episodes and the crash-safe, append-only episode store.

Every real interaction is precious: an episode is on disk (fsynced, atomically renamed, listed
with its checksum in the manifest) before the next one starts, and nothing is rewritten in place.

Layout of ``<run_dir>/episodes/``::

    000000.pt ...      one file per episode (torch.save of plain tensors / numbers / strings)
    manifest.jsonl     one JSON line per episode: {"index", "file", "sha256"}, written after it
    quarantine/        half-written or unlisted files set aside on open (never deleted)

Loading never executes code: files are read with ``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import torch

from gpreps.errors import StoreError

log = logging.getLogger(__name__)

FORMAT = "gpreps-episode-v1"


@dataclass
class Episode:
    """One real interaction.

    Attributes:
        index: position in the store (0, 1, ...), also the key of its randomness.
        context: ``(C,)`` the context s the episode ran in.
        omega: ``(W,)`` the lower-level parameters chosen by the upper-level policy.
        reward: r(tau, s) as measured.
        outcome: the trajectory tau, a dict of tensors (task-specific fields, e.g.
            ``ball: (T+1, 4)``).
        error: the task's accuracy metric (e.g. distance to target in m).
        flags: task flags (e.g. ``{"fell": 0.0}``).
        failed: the execution diverged (NaN / exploding states); stored but never used to learn.
        duration: seconds of real experience the episode took.
        failure: why it failed ("" if it did not), e.g. which outcome field was non-finite
            (stored only for a failed episode).
    """

    index: int
    context: torch.Tensor
    omega: torch.Tensor
    reward: float
    outcome: dict[str, torch.Tensor]
    error: float = float("nan")
    flags: dict[str, float] = field(default_factory=dict)
    failed: bool = False
    duration: float = 0.0
    failure: str = ""

    def to_dict(self) -> dict[str, Any]:
        """Plain data for ``torch.save``. Tensors are cloned: an episode's fields are often views
        into a batch's tensors (batched execution), and ``torch.save`` writes a view's whole
        storage, which made each throwing episode of a 500-throw batch 5.7 MB instead of 11 kB."""

        def own(t: torch.Tensor) -> torch.Tensor:
            return t.detach().cpu().clone()

        d = {
            "format": FORMAT,
            "index": int(self.index),
            "context": own(self.context),
            "omega": own(self.omega),
            "reward": float(self.reward),
            "outcome": {k: own(v) for k, v in self.outcome.items()},
            "error": float(self.error),
            "flags": {k: float(v) for k, v in self.flags.items()},
            "failed": bool(self.failed),
            "duration": float(self.duration),
        }
        if self.failure:  # only then: the files of episodes that did not fail stay as they were
            d["failure"] = str(self.failure)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<dict>") -> Episode:
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise StoreError(f"{source} is not a gpreps episode (format tag missing or foreign)")
        try:
            return cls(
                index=int(d["index"]),
                context=d["context"],
                omega=d["omega"],
                reward=float(d["reward"]),
                outcome=dict(d["outcome"]),
                error=float(d["error"]),
                flags=dict(d["flags"]),
                failed=bool(d["failed"]),
                duration=float(d["duration"]),
                failure=str(d.get("failure", "")),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise StoreError(f"{source} is a malformed episode: {e!r}") from e


def roundoff_rtol(*ts: torch.Tensor) -> float:
    """Round-off tolerance of the least precise of ``ts`` (1e-6 in float64, 1e-3 below)."""
    low = any(t.is_floating_point() and torch.finfo(t.dtype).bits <= 32 for t in ts)
    return 1e-3 if low else 1e-6


def tensor_difference(a: torch.Tensor, b: torch.Tensor) -> str | None:
    """None if ``a`` and ``b`` agree (shape, values up to round-off, nan where nan), else why."""
    if tuple(a.shape) != tuple(b.shape):
        return f"shape {tuple(a.shape)} != {tuple(b.shape)}"
    if a.numel() == 0:
        return None
    rtol = roundoff_rtol(a, b)
    a, b = a.detach().to(torch.float64), b.detach().to(torch.float64)
    finite = torch.isfinite(a) & torch.isfinite(b)
    same_special = (a == b) | (torch.isnan(a) & torch.isnan(b))
    scale = float(b[finite].abs().max()) if bool(finite.any()) else 1.0
    tol = rtol * (1.0 + scale)
    bad = ~(same_special | (finite & ((a - b).abs() <= tol)))
    if not bool(bad.any()):
        return None
    i = tuple(int(j) for j in torch.nonzero(bad)[0])
    n = f"{int(bad.sum())} of {bad.numel()} entries differ"
    return f"{n}, e.g. at {i}: {float(a[i])!r} != {float(b[i])!r}"


def stack_outcomes(episodes: list[Episode]) -> dict[str, torch.Tensor]:
    """Stack the episodes' outcome dicts into one batched dict ``(N, ...)``."""
    keys = episodes[0].outcome.keys()
    return {k: torch.stack([e.outcome[k] for e in episodes]) for k in keys}


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[BinaryIO], None]) -> Path:
    """Write ``path`` crash-safely: ``write(f)`` fills a temporary file ``.<name>.tmp-<pid>``
    beside it, which is fsynced, atomically renamed over ``path``, and the directory fsynced.
    A crash leaves either the old file or the new one (and maybe a temporary file, which the
    store and the Trainer set aside on the next start)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    return path


def atomic_torch_save(obj: Any, path: Path) -> str:
    """:func:`atomic_write` of ``torch.save(obj)``; returns the sha256 of the written bytes."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    data = buf.getvalue()
    atomic_write(path, lambda f: f.write(data))
    return hashlib.sha256(data).hexdigest()


def safe_torch_load(path: Path, what: str) -> Any:
    """``torch.load(weights_only=True)`` with a clear error naming the file."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:  # unpickling errors, truncated zip, foreign objects
        # torch's own text is not shown: it suggests weights_only=False, which would run code
        # from the file
        raise StoreError(
            f"{what} {path} cannot be loaded safely ({type(e).__name__}): it is corrupt, "
            "truncated or not a file gpreps wrote"
        ) from e


def set_aside(path: Path, folder: Path, why: str) -> Path:
    """Move ``path`` into ``folder`` (never overwriting, never deleting); returns the new path."""
    folder.mkdir(exist_ok=True)
    name = path.name.lstrip(".")
    dest, n = folder / name, 0
    while dest.exists():
        n += 1
        dest = folder / f"{name}.{n}"
    shutil.move(str(path), dest)
    log.warning("set aside %s (%s) as %s", path, why, dest)
    return dest


class EpisodeStore:
    """Append-only episode store in ``root`` (created if missing).

    On open it verifies every manifest entry's checksum (a mismatch raises StoreError: recorded
    data is never silently dropped), adopts a complete episode file the manifest missed (a kill
    between rename and manifest line), and moves leftover temporary files to ``quarantine/``.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.manifest = self.root / "manifest.jsonl"
        self._episodes: list[Episode] = []
        self._recover()

    # -- opening -------------------------------------------------------------------------
    def _quarantine(self, path: Path, why: str) -> None:
        set_aside(path, self.root / "quarantine", why)

    def _read_manifest(self) -> tuple[dict[int, dict], bool]:
        """The manifest's entries, and whether a torn last line was dropped (needs rewrite)."""
        entries: dict[int, dict] = {}
        torn = False
        if not self.manifest.exists():
            return entries, torn
        lines = self.manifest.read_bytes().split(b"\n")
        for i, raw in enumerate(lines):
            if not raw.strip():
                continue
            try:
                e = json.loads(raw)
                idx, name, digest = int(e["index"]), str(e["file"]), str(e["sha256"])
            except (ValueError, KeyError, TypeError):
                if i == len(lines) - 1 or all(not r.strip() for r in lines[i + 1 :]):
                    log.warning("dropping a torn last line of %s", self.manifest)
                    torn = True
                    continue
                raise StoreError(f"{self.manifest} line {i + 1} is corrupt: {raw[:80]!r}") from None
            entries[idx] = {"index": idx, "file": name, "sha256": digest}
        return entries, torn

    def _recover(self) -> None:
        for tmp in self.root.glob(".*.tmp-*"):
            self._quarantine(tmp, "half-written temporary file")
        entries, repaired = self._read_manifest()
        files = {int(p.stem): p for p in self.root.glob("[0-9]*.pt") if p.stem.isdigit()}
        for idx, path in sorted(files.items()):
            if idx in entries:
                continue
            # Renamed into place (so complete and fsynced) but the manifest line was lost.
            try:
                Episode.from_dict(safe_torch_load(path, "episode file"), str(path))
            except StoreError as e:
                self._quarantine(path, f"unlisted and unreadable: {e}")
                continue
            entries[idx] = {"index": idx, "file": path.name, "sha256": sha256_file(path)}
            repaired = True
            log.warning("adopted %s, which the manifest missed", path)
        expected = list(range(len(entries)))
        if sorted(entries) != expected:
            raise StoreError(
                f"{self.root}: episode indices {sorted(entries)} are not contiguous from 0; "
                "refusing to continue over a store with missing episodes"
            )
        episodes = []
        for idx in expected:
            e = entries[idx]
            path = self.root / e["file"]
            if not path.exists():
                raise StoreError(
                    f"{path} is listed in {self.manifest} but missing: restore the file (from a "
                    "backup; the run's later episodes and policy were learned from it), or start "
                    "a new run directory; gpreps does not continue a run with a lost episode"
                )
            digest = sha256_file(path)
            if digest != e["sha256"]:
                raise StoreError(
                    f"{path} fails its checksum (manifest {e['sha256'][:12]}..., file "
                    f"{digest[:12]}...): the recorded episode is corrupt; restore it from a "
                    "backup, or start a new run directory"
                )
            ep = Episode.from_dict(safe_torch_load(path, "episode file"), str(path))
            if ep.index != idx:
                raise StoreError(f"{path} holds episode {ep.index}, expected {idx}")
            episodes.append(ep)
        self._episodes = episodes
        if repaired:
            self._write_manifest_atomic(entries)

    def _write_manifest_atomic(self, entries: dict[int, dict]) -> None:
        text = "".join(json.dumps(entries[idx]) + "\n" for idx in sorted(entries))
        atomic_write(self.manifest, lambda f: f.write(text.encode()))

    # -- use -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._episodes)

    def __getitem__(self, i: int) -> Episode:
        return self._episodes[i]

    def __iter__(self):
        return iter(self._episodes)

    @property
    def episodes(self) -> list[Episode]:
        return list(self._episodes)

    def usable(self) -> list[Episode]:
        """The episodes that did not fail (the ones models and learners may use)."""
        return [e for e in self._episodes if not e.failed]

    def append(self, episode: Episode) -> None:
        """Persist ``episode`` (durably) and then add it. Its index must be ``len(self)``."""
        if episode.index != len(self._episodes):
            raise StoreError(
                f"episode index {episode.index} does not follow the store's {len(self._episodes)}"
            )
        name = f"{episode.index:06d}.pt"
        digest = atomic_torch_save(episode.to_dict(), self.root / name)
        line = json.dumps({"index": episode.index, "file": name, "sha256": digest}) + "\n"
        with open(self.manifest, "a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
        self._episodes.append(episode)
