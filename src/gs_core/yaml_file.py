"""Reading a YAML file that a user wrote: one error type per kind of file, naming the file."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml


def read_yaml(path: str | Path, what: str, error: type[Exception]) -> Any:
    """The document in `path`, or `error` saying it cannot be `what`: unreadable, not UTF-8,
    not YAML, or nested deeper than the parser's recursion reaches."""
    path = Path(path)
    try:
        return yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read {what}: {exc}") from exc
    except RecursionError as exc:
        raise error(f"{path}: nested too deeply to be {what}") from exc
