"""What a recording must hold before the diagnosis judges it (else a clear refusal).

A diagnosis compares the model with measured positions: it needs the robot the recording
was made with (as many markers as joints, when markers are recorded), a measured channel
with values in it, and enough measured samples for the registration (6 parameters), the
noise, a held-out split and the effects' parameters.  Fewer, and every figure it would
print (the noise, the registration, the verdict) would be confident and meaningless.
"""

from __future__ import annotations

import numpy as np

from ..params import RobotParams
from ..recording import Recording

#: fewest samples with a measured position (tip or a marker) that a diagnosis judges
MIN_SAMPLES = 50


def measured_samples(data: Recording) -> np.ndarray:
    """(N,) True where the sample has a measured tip or at least one marker coordinate."""
    ok = np.isfinite(data.tip).all(axis=1)
    if data.markers is not None:
        ok |= np.isfinite(data.markers).any(axis=(1, 2))
    return ok


def check_diagnosable(p: RobotParams, data: Recording, source: str = "the recording") -> None:
    """ValueError saying what is wrong, with the counts, unless `data` can be diagnosed
    with robot `p`."""
    if data.markers is not None and data.markers.shape[1] != p.n_joints:
        raise ValueError(
            f"{source} has markers m1..m{data.markers.shape[1]} but the robot has n_joints = "
            f"{p.n_joints} (one marker per joint): give the robot file the recording was made "
            "with (--robot FILE)")
    rows = (f"{len(data)} usable of {data.total_rows} data rows"
            + (f", {len(data.skipped_rows)} skipped for a missing input or a time not after the "
               "previous row's" if data.skipped_rows else ""))
    channels = {"tip": data.tip, "markers": data.markers, "tensions": data.T}
    if not any(v is not None and np.isfinite(v).any() for v in channels.values()):
        raise ValueError(f"{source}: no measured value at all ({rows}): every tip_*, m*_* and "
                         "T_* cell is empty or nan, so there is nothing to compare the model with")
    n = int(measured_samples(data).sum())
    if n == 0:
        raise ValueError(f"{source}: no measured position ({rows}): every tip_* and m*_* cell "
                         "is empty or nan; the diagnosis compares measured positions with the "
                         "model's (load-cell tensions alone are not enough)")
    if n < MIN_SAMPLES:
        raise ValueError(f"{source}: only {n} samples with a measured tip or marker ({rows}); "
                         f"a diagnosis needs at least {MIN_SAMPLES} (the registration, the noise, "
                         "a held-out split and the effects' parameters are fitted from them)")
