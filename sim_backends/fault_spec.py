"""Parsing the compact fault specs of the bus emulators: ``key=value,key=value,flag``.

Each emulator (sim_backends/dynamixel_bus.py, sim_backends/can_faults.py) has its own keys;
the items and the values are read here, with the same one-line errors.
"""
from __future__ import annotations

import math
from typing import Iterator

from rigvid.drivers.errors import ValidationError


def fault_items(text: str, help_text: str, flags: tuple[str, ...] = ()) -> Iterator[tuple[str, str]]:
    """``(key, value)`` of each comma-separated item of ``text``; a key in ``flags`` may stand alone
    (its value is then ""). ``help_text`` lists the keys for the error of an item without a value."""
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        key, sep, value = (piece.strip() for piece in item.partition("="))
        if key in flags and not sep:
            yield key, ""
        elif not sep or not value:
            raise ValidationError(f"fault {item!r}: expected KEY=VALUE ({help_text})")
        else:
            yield key, value


def fault_float(key: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValidationError(f"fault {key}={text}: not a number") from None
    if not math.isfinite(value):
        raise ValidationError(f"fault {key}={text}: not a finite number")
    return value


def fault_fraction(key: str, text: str) -> float:
    value = fault_float(key, text)
    if not 0.0 <= value <= 1.0:
        raise ValidationError(f"fault {key}={text}: must be a fraction in [0, 1]")
    return value


def fault_int(key: str, text: str) -> int:
    """An integer, decimal or with a 0x/0o/0b prefix."""
    try:
        return int(text, 0)
    except ValueError:
        raise ValidationError(f"fault {key}={text}: not an integer") from None


def fault_count(key: str, text: str) -> int:
    value = fault_int(key, text)
    if value < 0:
        raise ValidationError(f"fault {key}={text}: must be >= 0")
    return value
