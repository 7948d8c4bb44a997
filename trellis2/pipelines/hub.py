"""Hugging Face repo ids (``microsoft/TRELLIS.2-4B``) as pipeline folders: looked up in the local Hugging Face
cache, never downloaded.

The cache is ``HF_HUB_CACHE``, else ``HF_HOME/hub``, else ``~/.cache/huggingface/hub`` (the ``huggingface_hub``
convention); a repo ``owner/name`` lives in ``models--owner--name/`` with ``refs/<revision>`` naming the commit
whose files are in ``snapshots/<commit>/`` (what ``huggingface-cli download owner/name`` leaves there). A path
that exists locally always wins over a repo id of the same spelling.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Optional, Union

__all__ = ["PretrainedNotFoundError", "hf_hub_cache", "is_repo_id", "cached_snapshot", "resolve_pretrained"]

_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[A-Za-z0-9][\w.-]*$")


class PretrainedNotFoundError(FileNotFoundError):
    """Neither a local folder nor a repo id found in the Hugging Face cache; the message says where it looked."""


def hf_hub_cache() -> Path:
    """The Hugging Face hub cache folder: ``HF_HUB_CACHE``, else ``HF_HOME/hub``, else ``~/.cache/huggingface/hub``."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]).expanduser() / "hub"
    return Path.home() / ".cache" / "huggingface" / "hub"


def is_repo_id(value: Union[str, Path]) -> bool:
    """Whether ``value`` is spelled as a Hugging Face repo id ``owner/name`` (not ``./x``, ``/x`` or ``a/b/c``)."""
    return isinstance(value, str) and bool(_REPO_ID.match(value)) and ".." not in value


def cached_snapshot(repo_id: str, revision: str = "main", cache: Optional[Path] = None) -> Path:
    """The snapshot folder of ``repo_id`` at ``revision`` (a ref such as ``main``, or a commit) in the cache."""
    cache = hf_hub_cache() if cache is None else Path(cache)
    repo = cache / ("models--" + repo_id.replace("/", "--"))
    ref = repo / "refs" / revision
    commit = ref.read_text().strip() if ref.is_file() else revision
    snapshot = repo / "snapshots" / commit
    if snapshot.is_dir():
        return snapshot
    found = sorted(p.name for p in (repo / "snapshots").iterdir()) if (repo / "snapshots").is_dir() else []
    if ref.is_file():
        detail = f"{ref} names {commit!r} but {snapshot} does not exist"
    else:
        detail = f"no {ref}" + (f" (snapshots there: {', '.join(found)})" if found else f" and no {repo / 'snapshots'}")
    raise PretrainedNotFoundError(
        f"{repo_id!r} is not a local folder and not in the Hugging Face cache {cache} ({detail}); nothing is "
        f"downloaded: fetch it first (`huggingface-cli download {repo_id}`), point HF_HUB_CACHE or HF_HOME at the "
        f"cache holding it, or pass the local folder")


def resolve_pretrained(path: Union[str, Path]) -> Path:
    """A local pipeline folder or file as is; a repo id ``owner/name`` not present locally → its cached snapshot."""
    local = Path(path).expanduser()
    if local.exists() or not is_repo_id(str(path)):
        return local
    return cached_snapshot(str(path))
