"""The shard store behind a resumable quantization: one safetensors shard per finished batch in ``<output>.parts/``.

:class:`VQFFWriter` owns the work dir: its lock (one writer at a time), the job hash that a ``--resume`` must match
(:func:`job_differences` names what changed), the rank handshake under torchrun (every rank must see the same
folder), the shards themselves and the atomic assembly of the final file. :func:`check_output` guards an existing
output before anything runs.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from vqff_ns.distributed import DistributedContext, DistributedError, current
from vqff_ns.errors import InputError, OutputExistsError, OutputLockedError, ResumeMismatchError
from vqff_ns.io import write_atomic
from vqff_ns.quantize.stages import FeatureSetInfo, QuantizedBatch, assemble
from vqff_ns.vqff import VQFeatureField

SHARED_DIR_TIMEOUT_S = 30.0
"""How long a rank waits for files another rank wrote to show up in the work dir (network filesystems cache
directory listings) before it reports the folder as not shared."""

_SESSION_FILE = "session"
LOCK_FILE = "lock"
"""The work dir's lock: ``{"pid", "host", "token"}`` of the process writing the output, made with O_EXCL."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def acquire_lock(parts: Path, output: Path) -> str:
    """Takes the lock of a work dir (created with O_EXCL); returns its token.

    A lock of a live process, of another host, or one that cannot be read raises :class:`OutputLockedError`; the
    lock of a process that no longer runs on this host (killed, power loss) is taken over with a warning.
    """
    import socket
    import uuid

    lock = parts / LOCK_FILE
    host = socket.gethostname()
    token = uuid.uuid4().hex
    record = json.dumps({"pid": os.getpid(), "host": host, "token": token}).encode()
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            pass
        else:
            with os.fdopen(fd, "wb") as f:
                f.write(record)
            return token
        try:
            holder = json.loads(lock.read_text())
            pid, holder_host = int(holder["pid"]), str(holder["host"])
        except FileNotFoundError:  # released meanwhile: try again
            continue
        except (OSError, ValueError, KeyError, TypeError):
            raise OutputLockedError(
                f"{output} is locked by {lock}, which cannot be read: if no other run is writing {output}, delete "
                "the lock file and run again"
            ) from None
        if holder_host == host and not _pid_alive(pid):
            warnings.warn(
                f"taking over the stale lock {lock} of process {pid}, which no longer runs (it was killed or crashed)",
                stacklevel=3,
            )
            lock.unlink(missing_ok=True)
            continue
        raise OutputLockedError(
            f"{output} is being written by process {pid} on {holder_host} (lock {lock}); wait for it to finish, or "
            f"write another --output. If that process is gone, delete the lock file"
        )
    raise OutputLockedError(f"could not take the lock {lock} of {output}: another run keeps taking it")


def release_lock(parts: Path, token: str | None) -> None:
    """Removes the work dir's lock if it is still the one ``token`` took."""
    if token is None:
        return
    lock = parts / LOCK_FILE
    try:
        if json.loads(lock.read_text()).get("token") == token:
            lock.unlink()
    except (OSError, ValueError, AttributeError):
        pass


def job_differences(old: Any, new: Any, path: str = "", limit: int = 6) -> list[str]:
    """What differs between a recorded job and a new one, one ``name: old -> new`` entry per differing setting.

    Dicts are compared key by key (dotted names); lists of equal length element by element, summarised as
    ``name: k of n entries differ (e.g. [i]: old -> new)``. At most ``limit`` entries (then "...").
    """

    def short(value: Any) -> str:
        text = json.dumps(value, default=str)
        return text if len(text) <= 60 else text[:57] + "..."

    out: list[str] = []
    if isinstance(old, dict) and isinstance(new, dict):
        for key in sorted(set(old) | set(new), key=str):
            name = f"{path}.{key}" if path else str(key)
            if key not in old:
                out.append(f"{name}: (not recorded) -> {short(new[key])}")
            elif key not in new:
                out.append(f"{name}: {short(old[key])} -> (absent)")
            else:
                out.extend(job_differences(old[key], new[key], name, limit))
    elif isinstance(old, list) and isinstance(new, list) and len(old) == len(new) and old != new:
        differ = [i for i, (a, b) in enumerate(zip(old, new, strict=True)) if a != b]
        if all(not isinstance(v, dict | list) for v in old + new) and len(old) <= 8:
            out.append(f"{path}: {short(old)} -> {short(new)}")
        else:
            i = differ[0]
            out.append(
                f"{path}: {len(differ)} of {len(old)} entries differ (e.g. [{i}]: {short(old[i])} -> {short(new[i])})"
            )
    elif isinstance(old, list) and isinstance(new, list) and len(old) != len(new):
        out.append(f"{path}: {len(old)} entries -> {len(new)} entries")
    elif old != new:
        out.append(f"{path or 'job'}: {short(old)} -> {short(new)}")
    if len(out) > limit:
        out = [*out[:limit], f"... ({len(out) - limit} more)"]
    return out


def parts_dir(output: Path) -> Path:
    """The work dir of an output: ``<output>.parts/`` next to it (shards, manifest; shared by every rank)."""
    output = Path(output)
    return output.with_name(output.name + ".parts")


def check_output(output: Path, resume: bool = False, overwrite: bool = False) -> None:
    """Refuses an output that would destroy something, before any work: an existing file without ``overwrite``
    (:class:`~vqff_ns.errors.OutputExistsError`), a folder, ``resume`` and ``overwrite`` together. ``resume`` over
    an existing file is allowed while an interrupted run's ``<output>.parts/`` exists (that run replaces it)."""
    output = Path(output)
    parts = parts_dir(output)
    if resume and overwrite:
        raise InputError(
            f"--resume and --overwrite contradict each other: --resume continues the interrupted run in {parts}, "
            "--overwrite starts over; pass one of them"
        )
    if output.is_dir():
        raise InputError(f"--output {output} is a directory; give a file path such as {output / 'scene.vqff'}")
    if not (output.exists() or output.is_symlink()) or overwrite:
        return
    if resume and parts.is_dir():
        return
    if resume:
        raise OutputExistsError(
            f"{output} exists and there is no interrupted run to resume ({parts} is missing): pass --overwrite "
            "instead of --resume to write it again, or write another --output"
        )
    if parts.is_dir():
        raise OutputExistsError(
            f"{output} exists: pass --overwrite to replace it, or --resume to continue the interrupted run in {parts}"
        )
    raise OutputExistsError(f"{output} exists: pass --overwrite to replace it, or write another --output")


def _wait_until(ready: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not ready():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.2)
    return True


class VQFFWriter:
    """Streams batches to shard files next to the output and assembles the final file atomically.

    Shards live in ``<output>.parts/``. A manifest pins the job (frame names, batch size, quantization config); a
    resumed run with a different job is refused rather than mixing results, naming the settings that differ
    (:class:`~vqff_ns.errors.ResumeMismatchError`). The main process holds the folder's lock (:func:`acquire_lock`)
    until the file is written or the run fails, so a second writer of the same output is refused
    (:class:`~vqff_ns.errors.OutputLockedError`).

    In a distributed run every rank makes a writer (a collective): rank 0 prepares the folder and writes a fresh
    session token; every other rank must read that token and the same job hash back from the folder, which fails
    clearly when the folder is not shared or the ranks were given different inputs.

    Args:
        output: final .vqff path.
        job: JSON-able description of the job; must be identical when resuming (and on every rank).
        resume: keep and reuse finished shards of an interrupted run (otherwise they are discarded).
        distributed: the torchrun job this writer is part of (default: the current one, a single process outside).
    """

    def __init__(
        self,
        output: Path,
        job: dict[str, Any],
        resume: bool = False,
        distributed: DistributedContext | None = None,
    ) -> None:
        self.output = Path(output)
        self.parts = parts_dir(self.output)
        self.job_hash = hashlib.sha256(json.dumps(job, sort_keys=True, default=str).encode()).hexdigest()
        self.distributed = distributed or current()
        self._lock: str | None = None
        ctx = self.distributed
        token = None
        with ctx.collective_errors():
            if ctx.is_main:
                self._lock = acquire_lock(self._make_parts(), self.output)
                try:
                    token = self._prepare(job, resume)
                except BaseException:
                    self.release()
                    raise
        token = ctx.broadcast_object(token)
        with ctx.collective_errors():
            if not ctx.is_main:
                self._attach(token)

    def _make_parts(self) -> Path:
        """Creates the work dir (if new) so its lock can be taken."""
        self.parts.mkdir(parents=True, exist_ok=True)
        return self.parts

    def _prepare(self, job: dict[str, Any], resume: bool) -> str | None:
        manifest = self.parts / "manifest.json"
        if resume and manifest.is_file():
            previous = json.loads(manifest.read_text())
            if previous.get("job_hash") != self.job_hash:
                recorded = previous.get("job")
                new = json.loads(json.dumps(job, default=str))
                diff = job_differences(recorded, new) if isinstance(recorded, dict) else []
                raise ResumeMismatchError(
                    f"cannot resume: {self.parts} belongs to a different job"
                    + (f" ({'; '.join(diff)})" if diff else " (other frames, features or quantization settings)")
                    + "; give the same inputs and settings, or run without --resume to start over"
                )
        elif resume and self.completed():
            raise ResumeMismatchError(
                f"cannot resume: {self.parts} has finished batches but no manifest; delete it to start over"
            )
        else:
            for child in self.parts.iterdir():  # an earlier run's work: start over (the lock stays)
                if child.name == LOCK_FILE:
                    continue
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)
                else:
                    child.unlink()
            write_atomic(manifest, json.dumps({"job_hash": self.job_hash, "job": job}, default=str).encode())
        if not self.distributed.is_distributed:
            return None
        import uuid

        token = uuid.uuid4().hex
        write_atomic(self.parts / _SESSION_FILE, token.encode())
        return token

    def _attach(self, token: str) -> None:
        """A non-zero rank checks that it sees the folder rank 0 just prepared, for the same job."""
        rank = self.distributed.rank
        session = self.parts / _SESSION_FILE

        def sees_token() -> bool:
            try:
                return session.read_text() == token
            except OSError:
                return False

        if not _wait_until(sees_token, SHARED_DIR_TIMEOUT_S):
            raise DistributedError(
                f"rank {rank} does not see the work dir {self.parts} that rank 0 prepared: the output's folder must be "
                "on a filesystem shared by every rank (several hosts: NFS, Lustre, ...), and only one run may write "
                "an output at a time"
            )
        previous = json.loads((self.parts / "manifest.json").read_text())
        if previous.get("job_hash") != self.job_hash:
            raise DistributedError(
                f"rank {rank} describes a different job than rank 0 (frames, features or settings differ between "
                "ranks): every rank must see the same inputs and get the same arguments"
            )

    def release(self) -> None:
        """Gives up the lock (an interrupted or failed run); finished shards stay for ``--resume``."""
        release_lock(self.parts, self._lock)
        self._lock = None

    def abandon(self, discard: bool = False) -> None:
        """After a failure: gives up the lock, and in a single process removes the work dir when nothing in it can
        be resumed: no batch finished, or ``discard`` (the input was refused: a resume would meet the same input,
        and fixing it makes another job). Other failures (Ctrl-C, a crash) keep the finished batches for --resume.
        (Under torchrun other ranks may still be writing: the folder stays.)"""
        lock, self._lock = self._lock, None
        if lock is None:
            return
        if not self.distributed.is_distributed and (discard or not self.completed()):
            shutil.rmtree(self.parts, ignore_errors=True)
        else:
            release_lock(self.parts, lock)

    def shard_path(self, index: int) -> Path:
        return self.parts / f"batch_{index:05d}.safetensors"

    def completed(self) -> set[int]:
        """Indices of batches whose shard is complete on disk."""
        return {int(p.stem.split("_")[1]) for p in self.parts.glob("batch_*.safetensors")}

    def write_batch(self, index: int, batch: QuantizedBatch) -> None:
        from safetensors.numpy import save

        meta = {"frame_names": batch.frame_names, "sets": list(batch.codebooks), "timings": batch.timings}
        if batch.feature_size is not None:
            meta["feature_size"] = list(batch.feature_size)
        write_atomic(self.shard_path(index), save(batch.to_tensors(), metadata={"meta": json.dumps(meta)}))

    def read_batch(self, index: int) -> QuantizedBatch:
        from safetensors.numpy import load

        raw = self.shard_path(index).read_bytes()
        header_len = int.from_bytes(raw[:8], "little")
        meta = json.loads(json.loads(raw[8 : 8 + header_len])["__metadata__"]["meta"])
        return QuantizedBatch.from_tensors(load(raw), meta)

    def _missing(self, batches: Iterable[int]) -> list[int]:
        wanted = set(batches)
        if self.distributed.is_distributed:
            # Shards of other ranks: stat each (a fresh lookup), allowing for a network filesystem's caches.
            _wait_until(lambda: all(self.shard_path(i).is_file() for i in wanted), SHARED_DIR_TIMEOUT_S)
            return sorted(i for i in wanted if not self.shard_path(i).is_file())
        return sorted(wanted - self.completed())

    def finalize(
        self,
        num_batches: int,
        sets: dict[str, FeatureSetInfo],
        metadata: dict[str, Any] | None = None,
        fitted: Callable[[tuple[int, int], tuple[int, int]], dict[str, Any]] | None = None,
    ) -> VQFeatureField:
        """Assembles the finished batches into the file (atomically) and removes the work dir. ``fitted``: metadata
        entries that depend on the label maps' (H, W) and the feature maps' (h, w), given them once they are
        assembled (they replace ``metadata``'s own, in place)."""
        missing = self._missing(range(num_batches))
        if missing and self.distributed.is_distributed:
            raise DistributedError(
                f"cannot finalize: the shards of batches {missing} are not in {self.parts} as seen from rank 0, though "
                "every rank reported its batches done; the output's folder must be on a filesystem shared by every rank"
            )
        if missing:
            raise RuntimeError(f"cannot finalize: batches {missing} are not finished")
        vqff = assemble([self.read_batch(i) for i in range(num_batches)], sets, metadata)
        if fitted is not None:
            vqff.metadata.update(fitted(vqff.image_size, vqff.feature_map_size))
        vqff.save(self.output)
        shutil.rmtree(self.parts, ignore_errors=True)  # the lock too
        self._lock = None
        return vqff
