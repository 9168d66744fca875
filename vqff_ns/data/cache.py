"""On-disk cache of teacher features, content-addressed by the images and everything that produced the features.

A key is the SHA-256 over: a kind ("clip-pyramid", "dino", ...), the encoder's spec and name (the name carries the
checksum of a local checkpoint), the kind's own config, and every image's shape, dtype and pixel bytes, in order.
Moving or renaming files keeps the key; changing one pixel, the encoder or the tiling changes it. Entries are
safetensors files (no pickle) written atomically, so an interrupted run never leaves a half-written entry.

The directory is ``cache_dir`` when given, else ``$VQFF_NS_CACHE_DIR``, else ``$XDG_CACHE_HOME/vqff_ns``, else
``~/.cache/vqff_ns``; never the working directory.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from vqff_ns.io import write_atomic

CACHE_DIR_ENV = "VQFF_NS_CACHE_DIR"
"""Environment variable that overrides the default cache directory."""

CACHE_FORMAT_VERSION = 1
"""Part of every key: bumping it invalidates every entry."""

_METADATA_KEY = "vqff_ns_cache"


def default_cache_dir() -> Path:
    """``$VQFF_NS_CACHE_DIR``, else ``$XDG_CACHE_HOME/vqff_ns``, else ``~/.cache/vqff_ns``."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]).expanduser()
    if os.environ.get("XDG_CACHE_HOME"):
        return Path(os.environ["XDG_CACHE_HOME"]).expanduser() / "vqff_ns"
    return Path("~/.cache/vqff_ns").expanduser()


def cache_key(
    kind: str,
    images: Iterable[np.ndarray | Tensor],
    encoder: Mapping[str, Any],
    config: Mapping[str, Any],
) -> str:
    """Hex SHA-256 identifying the features of ``kind`` computed from ``images`` with ``encoder`` and ``config``.

    Args:
        kind: what is cached, e.g. "clip-pyramid".
        images: the images exactly as they are encoded (arrays or tensors; shape, dtype and bytes are hashed).
        encoder: JSON-serializable description of the encoder: its ``spec()`` plus its ``name``.
        config: JSON-serializable settings of the computation that change its result.
    """
    digest = hashlib.sha256()
    header = {"version": CACHE_FORMAT_VERSION, "kind": kind, "encoder": encoder, "config": config}
    digest.update(json.dumps(header, sort_keys=True, default=str).encode())
    count = 0
    for image in images:
        array = image.detach().cpu().numpy() if isinstance(image, Tensor) else np.asarray(image)
        array = np.ascontiguousarray(array)
        digest.update(f"|{array.dtype.str}{array.shape}|".encode())
        digest.update(memoryview(array).cast("B"))
        count += 1
    digest.update(f"|{count} images".encode())
    return digest.hexdigest()


class FeatureCache:
    """A directory of cached feature tensors, one safetensors file per key.

    Args:
        directory: where entries live; None for :func:`default_cache_dir`. Created on the first save.
    """

    def __init__(self, directory: str | os.PathLike | None = None) -> None:
        self.directory = Path(directory).expanduser() if directory is not None else default_cache_dir()

    def path(self, key: str) -> Path:
        """File of the entry ``key``."""
        return self.directory / f"{key}.safetensors"

    def load(self, key: str) -> tuple[dict[str, Tensor], dict[str, Any]] | None:
        """The tensors and metadata stored under ``key``, or None when there is no usable entry.

        An unreadable entry (truncated by a crash of another writer, or of another format) is a miss and is
        overwritten by the next save.
        """
        path = self.path(key)
        if not path.is_file():
            return None
        from safetensors import safe_open

        try:
            tensors = {}
            with safe_open(str(path), framework="pt") as f:
                meta = json.loads((f.metadata() or {}).get(_METADATA_KEY, "{}"))
                for name in f.keys():
                    tensors[name] = f.get_tensor(name)
        except Exception as err:  # a corrupt entry must not stop training: recompute and overwrite it
            from nerfstudio.utils.rich_utils import CONSOLE

            CONSOLE.print(f"[yellow]Ignoring unreadable feature cache entry {path} ({type(err).__name__}: {err})")
            return None
        if meta.get("key") != key:
            return None
        return tensors, meta

    def save(self, key: str, tensors: Mapping[str, Tensor], metadata: Mapping[str, Any] | None = None) -> Path:
        """Stores ``tensors`` (moved to CPU, made contiguous) and JSON ``metadata`` under ``key``, atomically."""
        from safetensors.torch import save

        meta = {**(metadata or {}), "key": key}
        data = save(
            {name: t.detach().cpu().contiguous() for name, t in tensors.items()},
            metadata={_METADATA_KEY: json.dumps(meta, default=str)},
        )
        path = self.path(key)
        write_atomic(path, data)
        return path
