"""Faults the CAN actuator emulator injects, parsed from a compact spec string.

``drop=0.05,errors=3,busoff,overtemp=0x04,temp=0x02:85,overload=0x02@0.2,seed=7``:

* ``drop=FRACTION``: that fraction of replies is lost (``drop=1``: a dead line).
* ``errors=N``: N bus-error frames (a noisy line; a driver tolerates them).
* ``busoff``: one bus-off error frame, then the bus is silent (the host adapter gave up).
* ``overtemp=CAN_ID``: that actuator's coil overheats: it reports 110 C and error 0xC and
  switches itself off (cleared by the clear-error frame).
* ``temp=CAN_ID:CELSIUS``: that actuator reports this coil temperature, no error of its own.
* ``overload=CAN_ID[@SECONDS]``: after SECONDS (default 0.2) of commanded motion, error 0xE
  and it switches itself off.
* ``seed=INT``: the random generator of ``drop``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from rigvid.drivers.can_mit import MAX_STANDARD_ID
from rigvid.drivers.errors import ValidationError
from rigvid.sim_backends.fault_spec import fault_count, fault_float, fault_fraction, fault_int, fault_items

OVERTEMP_C = 110
FAULT_SPEC_HELP = ("comma-separated: drop=FRACTION, errors=N, busoff, overtemp=CAN_ID, temp=CAN_ID:CELSIUS, "
                   "overload=CAN_ID[@SECONDS], seed=INT")


@dataclass(frozen=True)
class CanFaultSpec:
    drop_fraction: float = 0.0
    error_frames: int = 0
    bus_off: bool = False
    overtemp: tuple[int, ...] = ()
    temperatures: tuple[tuple[int, int], ...] = ()  # (CAN id, degrees C)
    overloads: tuple[tuple[int, float], ...] = ()  # (CAN id, seconds of motion)
    seed: int | None = None


def parse_can_faults(text: str) -> CanFaultSpec:
    spec = CanFaultSpec()
    for key, value in fault_items(text, FAULT_SPEC_HELP, flags=("busoff",)):
        if key == "busoff" and not value:
            spec = replace(spec, bus_off=True)
        elif key == "drop":
            spec = replace(spec, drop_fraction=fault_fraction(key, value))
        elif key == "errors":
            spec = replace(spec, error_frames=fault_count(key, value))
        elif key == "overtemp":
            spec = replace(spec, overtemp=spec.overtemp + (_can_id(key, value),))
        elif key == "temp":
            id_text, colon, celsius = value.partition(":")
            if not colon:
                raise ValidationError(f"fault temp={value}: expected CAN_ID:CELSIUS")
            c = fault_count(key, celsius)
            if c > 255:
                raise ValidationError(f"fault temp={value}: the reply carries 0..255 C")
            spec = replace(spec, temperatures=spec.temperatures + ((_can_id(key, id_text), c),))
        elif key == "overload":
            id_text, at, seconds = value.partition("@")
            after = fault_float(key, seconds) if at else 0.2
            if after < 0.0:
                raise ValidationError(f"fault overload={value}: delay must be >= 0")
            spec = replace(spec, overloads=spec.overloads + ((_can_id(key, id_text), after),))
        elif key == "seed":
            spec = replace(spec, seed=fault_int(key, value))
        else:
            raise ValidationError(f"unknown fault {key!r} ({FAULT_SPEC_HELP})")
    return spec


def _can_id(key: str, text: str) -> int:
    value = fault_int(key, text)
    if not 1 <= value <= MAX_STANDARD_ID:
        raise ValidationError(f"fault {key}: CAN id {text} outside 0x001..0x7FF")
    return value
