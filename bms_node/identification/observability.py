"""Where on the OCV a voltage error leaves how much SOC open (for identify's report).

On a flat OCV (the LiFePO4 plateau) a few mV of model error hide tens of % of SOC; an
estimator can only converge where the slope is steep compared with its model's error. Per
SOC band this gives the OCV's rise and the SOC an error of a given size spans there (the
error divided by the band's mean slope). Pure arithmetic on the cell file's OCV table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bms_node.model.params import CellParams

ERRORS_V = (0.002, 0.005, 0.020)  # voltage errors the report shows (V)


@dataclass(frozen=True)
class BandResolution:
    """One SOC band: its bounds (fraction), OCV rise (V), mean slope (V per unit SOC) and
    the SOC span (fraction, inf on a flat band) each of ``errors_v`` corresponds to."""

    soc_low: float
    soc_high: float
    ocv_rise_v: float
    slope_v_per_soc: float
    open_soc: tuple[float, ...]


def soc_resolution(cell: CellParams, errors_v: tuple[float, ...] = ERRORS_V,
                   bands: int = 20) -> list[BandResolution]:
    """Split SOC [0, 1] into ``bands`` equal bands (5 % each: LFP knees are narrow); per
    band the OCV rise and the SOC that each voltage error in ``errors_v`` (V) spans at the
    band's mean OCV slope."""
    edges = np.linspace(0.0, 1.0, bands + 1)
    ocv = np.interp(edges, np.asarray(cell.soc_axis, float), np.asarray(cell.ocv_v, float))
    out = []
    for low, high, v_low, v_high in zip(edges[:-1], edges[1:], ocv[:-1], ocv[1:],
                                        strict=True):
        rise = float(v_high - v_low)
        slope = rise / float(high - low)
        spans = tuple(e / slope if slope > 0.0 else np.inf for e in errors_v)
        out.append(BandResolution(float(low), float(high), rise, slope, spans))
    return out


def format_resolution(rows: list[BandResolution], errors_v: tuple[float, ...] = ERRORS_V
                      ) -> list[str]:
    """Report lines for :func:`soc_resolution` (spans over 100 % print as 'all')."""
    heads = "".join(f"{f'±{e * 1e3:g} mV':>9s}" for e in errors_v)
    out = ["where the voltage can place SOC (the OCV table's slope per band; the SOC a "
           "voltage error of this size hides there: an estimator converges only where its "
           "model error, the open-loop RMSE above, hides little):",
           f"    SOC %   OCV rise mV   mV per % SOC{heads}"]
    for r in rows:
        spans = "".join(f"{'all' if s > 1.0 else f'{100 * s:.1f} %':>9s}" for s in r.open_soc)
        out.append(f"  {100 * r.soc_low:5.0f}–{100 * r.soc_high:<4.0f}{1e3 * r.ocv_rise_v:11.1f} "
                   f"{10 * r.slope_v_per_soc:14.2f}{spans}")
    return out
