"""The validated config as frozen dataclasses: sensors, their sources, noise, params, estimates.

:mod:`roamcal.config.validate` builds these from YAML; every other module reads them. Missing
values are the kind's defaults from :data:`roamcal.models.SPECS`, so a config holds only what
the user wrote plus what validation filled in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from roamcal.geometry import Datum
from roamcal.kinds import SensorKind
from roamcal.models import SPECS


@dataclass(frozen=True)
class SensorConfig:
    """One sensor's entry of the config, validated; defaults filled in by the validator."""

    name: str
    kind: SensorKind
    topic: str | None = None
    file: str | None = None
    columns: dict[str, str] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    fields: dict[str, str] = field(default_factory=dict)
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    noise: dict[str, float] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)
    estimate: tuple[str, ...] = ()
    stamp: str = "header"  # header | log: which time to use for ROS messages
    robust: str = "none"  # none | huber | cauchy
    delimiter: str | None = None  # CSV: "," or "whitespace"; None = sniff
    msgtype: str | None = None  # expected message type of the topic, if the user names one
    planar: bool = False  # pose sources: only x, y and yaw of each pose are used
    parent_frame: str | None = None  # pose from a tf topic: the world frame (e.g. map)
    child_frame: str | None = None  # pose from a tf topic: the tracked frame (e.g. base_link)

    def param(self, name: str) -> Any:
        """Return a parameter's initial value (config ``params:`` or the kind's default)."""
        if name in self.params:
            return self.params[name]
        return SPECS[self.kind].param(name).default

    @property
    def source_label(self) -> str:
        """Topic or file, for messages."""
        return self.topic or self.file or self.name

    @property
    def field_unset(self) -> bool:
        """True for a magnetometer whose field is neither estimated nor given (params.field).

        An all-zero params.field counts as not given: no real field is zero.
        """
        return (self.kind == SensorKind.MAGNETOMETER and "field" not in self.estimate
                and not np.any(np.asarray(self.params.get("field", 0.0), float)))

    @property
    def effective_estimate(self) -> tuple[str, ...]:
        """What the graphs estimate: ``estimate:``, plus a magnetometer field that is unset.

        No graph holds a value guessed from the data fixed; see :func:`field_note`.
        """
        return (*self.estimate, "field") if self.field_unset else self.estimate

    def field_note(self) -> str:
        """The note a graph adds when it estimates an unset magnetometer field."""
        return (f"{self.name}.field: estimated although estimate: does not list it, because "
                f"params.field does not give it (a guessed field held fixed biases hard iron "
                f"and the lever arm); set params.field [E, N, U] to hold it fixed")


@dataclass(frozen=True)
class SolverConfig:
    """Settings of the batch solve; ``verbose`` prints one line per LM iteration to stderr."""

    max_iterations: int = 100
    relative_tolerance: float = 1e-6
    verbose: bool = False


@dataclass(frozen=True)
class Config:
    """A whole validated config; ``datum`` None means ``auto`` (first GNSS fix)."""

    sensors: dict[str, SensorConfig]
    datum: Datum | None = None
    keyframe_rate: float = 10.0
    solver: SolverConfig = field(default_factory=SolverConfig)
    path: str = "<config>"
    sha256: str = ""

    def to_dict(self) -> dict[str, Any]:
        """Return the effective config (defaults filled in) in the file schema."""
        out: dict[str, Any] = {
            "datum": "auto" if self.datum is None else self.datum.__dict__.copy(),
            "keyframe_rate": self.keyframe_rate,
            "solver": self.solver.__dict__.copy(),
            "sensors": {},
        }
        for name, s in self.sensors.items():
            spec = SPECS[s.kind]
            entry: dict[str, Any] = {"kind": s.kind.value}
            for key in ("topic", "file", "msgtype", "parent_frame", "child_frame"):
                if getattr(s, key) is not None:
                    entry[key] = getattr(s, key)
            for key in ("columns", "units", "fields"):
                if getattr(s, key):
                    entry[key] = dict(getattr(s, key))
            entry["position"] = list(s.position)
            entry["rotation_rpy"] = list(s.rotation_rpy)
            entry["noise"] = {**spec.noise_defaults, **s.noise}
            entry["params"] = {p.name: _plain(s.param(p.name)) for p in spec.params}
            entry["estimate"] = list(s.estimate)
            entry["stamp"] = s.stamp
            entry["robust"] = s.robust
            if s.planar:
                entry["planar"] = True
            out["sensors"][name] = entry
        return out


def _plain(value: Any) -> Any:
    """Turn numpy values into plain lists/floats for YAML."""
    return np.asarray(value, dtype=float).tolist()
