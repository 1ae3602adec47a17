"""What leaves the server: messages without traceback frames or absolute server paths.

Job messages, chunk errors and log lines can carry an exception's text (a Ray task error holds the worker's
whole traceback; an OSError names the file). API responses pass them through `public_text`: traceback frames
are dropped, a path under the data dir becomes relative to it (the form artefact records use), and any other
absolute path keeps only its file name. The full text stays in the server's log.
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path
from typing import Any

_FRAME = re.compile(r'^\s*File "[^"]*", line \d+')
# an absolute path of at least two components, not part of a URL or of a relative path
_ABS_PATH = re.compile(r"(?<![\w.:/~-])/(?:[^\s/'\"(),:;<>]+/)+[^\s/'\"(),:;<>]*")


@lru_cache(maxsize=16)
def _roots(data_dir: Path) -> tuple[str, ...]:
    """The data dir's spellings to strip (resolved and as given), longest first, each ending in '/'."""
    roots = {str(data_dir.resolve()), str(data_dir.absolute())}
    return tuple(r.rstrip("/") + "/" for r in sorted(roots, key=len, reverse=True))


def public_text(text: str, data_dir: Path | None = None) -> str:
    if "/" not in text and "File " not in text and "Traceback" not in text:
        return text  # no path, no frame: the common case of a status message
    kept = []
    in_frame = False
    for line in text.splitlines():
        if line.lstrip().startswith("Traceback (most recent call last)"):
            continue
        if _FRAME.match(line):
            in_frame = True  # the frame's source line and caret markers follow, indented further
            continue
        if in_frame and line.startswith("    "):
            continue
        in_frame = False
        kept.append(line)
    out = "\n".join(kept)
    if data_dir is not None:
        for root in _roots(data_dir):
            out = out.replace(root, "")
    return _ABS_PATH.sub(lambda m: "…/" + m.group(0).rstrip("/").rsplit("/", 1)[-1], out)


def public_json(value: Any, data_dir: Path | None = None) -> Any:
    """`public_text` applied to every string inside a JSON value (artefact meta, job results)."""
    if isinstance(value, str):
        return public_text(value, data_dir)
    if isinstance(value, dict):
        return {k: public_json(v, data_dir) for k, v in value.items()}
    if isinstance(value, list):
        return [public_json(v, data_dir) for v in value]
    return value
