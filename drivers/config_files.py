"""Reading the YAML configuration files (CAN arm configs, safety configs) with one-line errors."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from rigvid.drivers.errors import ValidationError


def read_yaml(path: str | os.PathLike[str], what: str) -> Any:
    """The YAML document at ``path``; ValidationError saying ``what`` it was and why it cannot be read."""
    path = Path(path)
    try:
        return yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ValidationError(f"{what} {path}: no such file") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ValidationError(f"{what} {path}: unreadable ({str(exc).splitlines()[0]})") from None
