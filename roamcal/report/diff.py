"""Compare two calibrations parameter by parameter: the change, and the change in sigmas.

For each parameter in either file: the values A and B, the change Δ = B − A per element and
Δ / σ with σ = sqrt(σ_A² + σ_B²) (a fixed parameter's sigma counts as 0; a parameter fixed in
both files has no Δ/σ). |Δ/σ| above 3 means the two runs disagree beyond their uncertainty:
the sensor moved, or one of the logs did not excite that parameter as its sigma claims.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from roamcal.config.calibration_file import load_calibration, sensor_entries
from roamcal.errors import GateFailed, RoamcalError

#: |Δ/σ| above this is flagged as a real difference.
FLAG_SIGMAS = 3.0


class DiffError(RoamcalError):
    """The comparison cannot give a verdict: a NaN threshold, or nothing to compare."""


@dataclass(frozen=True)
class ParamDiff:
    """One parameter of the comparison (arrays flattened; None where a side lacks it)."""

    key: str
    unit: str
    shape: tuple[int, ...]
    a: np.ndarray | None
    b: np.ndarray | None
    sigma_a: np.ndarray | None
    sigma_b: np.ndarray | None
    status: str  # "compared", "only in A", "only in B", "fixed in both", "shape differs"

    @property
    def delta(self) -> np.ndarray | None:
        """Return B − A per element (None unless both sides have the same shape)."""
        if self.a is None or self.b is None or self.a.shape != self.b.shape:
            return None
        return self.b - self.a

    @property
    def sigmas(self) -> np.ndarray | None:
        """Return Δ/σ per element (None when not comparable or σ is 0)."""
        d = self.delta
        if d is None or self.status != "compared":
            return None
        sa = self.sigma_a if self.sigma_a is not None else np.zeros_like(d)
        sb = self.sigma_b if self.sigma_b is not None else np.zeros_like(d)
        s = np.sqrt(sa ** 2 + sb ** 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(s > 0, d / s, np.where(d == 0, 0.0, np.inf))

    @property
    def max_sigmas(self) -> float | None:
        """Return the largest |Δ/σ| over the elements."""
        s = self.sigmas
        return None if s is None or not len(s) else float(np.max(np.abs(s)))

    @property
    def flagged(self) -> bool:
        """Return True when the change exceeds :data:`FLAG_SIGMAS`."""
        m = self.max_sigmas
        return m is not None and m > FLAG_SIGMAS


def _array(x: Any) -> np.ndarray | None:
    if x is None:
        return None
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return None
    return arr


def _params(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out = {}
    for sensor, entries in sensor_entries(doc).items():
        for name, entry in entries.items():
            if isinstance(entry, dict) and "value" in entry:
                out[f"{sensor}.{name}"] = entry
    return out


def compare(a: dict[str, Any], b: dict[str, Any]) -> list[ParamDiff]:
    """Compare two calibration documents; parameters in A's order, then those only in B."""
    pa, pb = _params(a), _params(b)
    keys = list(pa) + [k for k in pb if k not in pa]
    out = []
    for key in keys:
        ea, eb = pa.get(key), pb.get(key)
        va = _array(ea.get("value")) if ea else None
        vb = _array(eb.get("value")) if eb else None
        sa = _array(ea.get("sigma")) if ea else None
        sb = _array(eb.get("sigma")) if eb else None
        shape = (va if va is not None else vb if vb is not None else np.zeros(0)).shape
        if ea is None:
            status = "only in B"
        elif eb is None:
            status = "only in A"
        elif va is None or vb is None or va.shape != vb.shape:
            status = "shape differs"
        elif sa is None and sb is None:
            status = "fixed in both"
        else:
            status = "compared"
        unit = str((ea or eb or {}).get("unit", ""))
        flat = [None if x is None else x.reshape(-1) for x in (va, vb, sa, sb)]
        for i, (x, v) in enumerate(((flat[2], flat[0]), (flat[3], flat[1]))):
            if x is not None and v is not None and x.shape != v.shape:
                flat[2 + i] = None
        out.append(ParamDiff(key, unit, tuple(shape), *flat, status=status))
    return out


def compare_files(path_a: str | Path, path_b: str | Path) -> list[ParamDiff]:
    """Compare two calibration.yaml files (ConfigError naming a file that is not one)."""
    return compare(load_calibration(path_a), load_calibration(path_b))


def gate(diffs: list[ParamDiff], fail_above: float | None) -> None:
    """Apply ``diff --fail-above``: GateFailed when a parameter differs by more sigmas.

    DiffError (exit 2, bad input) for a threshold that is not a number >= 0, and when no
    parameter could be compared in sigmas: a gate with nothing to check must not pass.
    """
    if fail_above is None:
        return
    if not math.isfinite(fail_above) or fail_above < 0:
        raise DiffError(f"--fail-above {fail_above:g}: expected a number of sigmas >= 0")
    worst = max((d.max_sigmas for d in diffs if d.max_sigmas is not None), default=None)
    if worst is None:
        counts = ", ".join(sorted({d.status for d in diffs})) or "no parameters"
        raise DiffError(f"--fail-above {fail_above:g}: no parameter is compared in sigmas "
                        f"({counts}); the two files share no estimated parameter")
    if worst > fail_above:
        over = [d.key for d in diffs if (d.max_sigmas or 0) > fail_above]
        raise GateFailed(f"{', '.join(over)} differ by more than {fail_above:g} sigma "
                         f"(largest {worst:.2f})")


def _list(x: np.ndarray | None) -> list[float | None] | None:
    if x is None:
        return None
    return [float(v) if math.isfinite(v) else None for v in x]


def diff_doc(diffs: list[ParamDiff], path_a: str | Path = "A", path_b: str | Path = "B"
             ) -> dict[str, Any]:
    """Return the comparison as a JSON-ready document."""
    params = []
    for d in diffs:
        m = d.max_sigmas
        params.append({"key": d.key, "unit": d.unit, "shape": list(d.shape), "status": d.status,
                       "a": _list(d.a), "b": _list(d.b), "sigma_a": _list(d.sigma_a),
                       "sigma_b": _list(d.sigma_b), "delta": _list(d.delta),
                       "sigmas": _list(d.sigmas),
                       "max_sigmas": m if m is None or math.isfinite(m) else None,
                       "flagged": d.flagged})
    worst = [d.max_sigmas for d in diffs if d.max_sigmas is not None]
    return {"a": str(path_a), "b": str(path_b), "flag_sigmas": FLAG_SIGMAS,
            "max_sigmas": (max(worst) if worst and math.isfinite(max(worst)) else None),
            "flagged": [d.key for d in diffs if d.flagged], "params": params}


def _fmt(x: np.ndarray | None, s: np.ndarray | None) -> str:
    if x is None:
        return "—"
    return "\n".join(f"{v:.6g}" + ("" if s is None else f" ± {e:.2g}")
                     for v, e in zip(x, s if s is not None else [None] * len(x), strict=True))


def terminal_table(diffs: list[ParamDiff], path_a: str | Path = "A", path_b: str | Path = "B"
                   ) -> Any:
    """Build a rich table: A ± σ, B ± σ, Δ and Δ/σ per element; flagged rows in yellow."""
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=f"A = {path_a}\nB = {path_b}", title_justify="left", pad_edge=False,
                  caption=f"Δ = B − A; Δ/σ with σ = √(σA² + σB²); |Δ/σ| > {FLAG_SIGMAS:g} "
                          "flagged", caption_justify="left")
    for col in ("parameter", "unit", "A ± σ", "B ± σ", "Δ", "Δ/σ", ""):
        table.add_column(col, overflow="fold",
                         justify="right" if col in ("Δ", "Δ/σ") else "left")
    for d in diffs:
        delta = d.delta
        sig = d.sigmas
        mark = "[yellow]differs[/]" if d.flagged else ("" if d.status == "compared"
                                                       else escape(d.status))
        table.add_row(escape(d.key), escape(d.unit), escape(_fmt(d.a, d.sigma_a)),
                      escape(_fmt(d.b, d.sigma_b)),
                      "—" if delta is None else "\n".join(f"{v:+.3g}" for v in delta),
                      "—" if sig is None else "\n".join(f"{v:+.2f}" for v in sig), mark)
    return table
