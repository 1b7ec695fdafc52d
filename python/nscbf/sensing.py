"""What the controller sees: the [sensor] table's skeleton tracker and joint encoders.

The tracker captures every body part at `rate_hz` (capture m at t = m / rate_hz, snapped to the tick
grid); a capture reaches the controller `latency_s` later, with Gaussian noise on each end of each part
(std `position_noise_m`, or `part_noise_m["person/part"]`) and on the velocity the tracker estimates
(`velocity_noise_m_s`; the noise-free value is the true velocity at capture). Each update of each part
is lost with probability `dropout_probability` at the start of a burst of `dropout_updates` updates.
Between the updates that arrive, the controller holds the last one or extrapolates it with its velocity
(`prediction`). The capture at t = 0 always arrives and stands for the tracker's state before the
episode, so the controller has an estimate from the first tick.

The joint encoders add Gaussian noise to q and qd (`joint_position_noise_rad`, `joint_velocity_noise_rad_s`).

Every random draw comes from `scenario.seed`, one stream per kind (positions, velocities, dropouts,
joints), so the same seed gives the same estimate whatever else changes, and all of it is
precomputed before the episode: the tick only indexes arrays.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from nscbf.people import PartMotion
from nscbf.scenario import SensorSpec

F64 = NDArray[np.float64]

STREAMS = {"positions": 1, "velocities": 2, "dropouts": 3, "joints": 4}


def rng(seed: int, stream: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, STREAMS[stream]]))


def tracked(spec: SensorSpec, truth: PartMotion, part_names: list[str], dt: float, seed: int) -> tuple[PartMotion, F64]:
    """The controller's estimate of every part at every tick, and the age (s) of the capture it comes
    from (N, P): 0 with an exact sensor."""
    n, p = truth.a.shape[:2]
    if spec.rate_hz is None and spec.latency_s == 0 and spec.position_noise_m == 0 and not spec.part_noise_m \
            and spec.velocity_noise_m_s == 0 and spec.dropout_probability == 0:
        return truth, np.zeros((n, p))
    period = 1.0 / spec.rate_hz if spec.rate_hz is not None else dt
    capture_tick = np.unique(np.round(np.arange(0.0, n * dt, period) / dt).astype(int))
    capture_tick = capture_tick[capture_tick < n]
    m = capture_tick.size
    arrive_tick = capture_tick + int(round(spec.latency_s / dt))

    sigma = np.array([spec.part_noise_m.get(name, spec.position_noise_m) for name in part_names])
    pos_rng, vel_rng = rng(seed, "positions"), rng(seed, "velocities")
    noise_a = pos_rng.standard_normal((m, p, 3)) * sigma[None, :, None]
    noise_b = pos_rng.standard_normal((m, p, 3)) * sigma[None, :, None]
    noise_va = vel_rng.standard_normal((m, p, 3)) * spec.velocity_noise_m_s
    noise_vb = vel_rng.standard_normal((m, p, 3)) * spec.velocity_noise_m_s
    same = np.all(truth.a == truth.b, axis=(0, 2))  # spheres: one centre, one noise draw
    noise_b[:, same] = noise_a[:, same]
    noise_vb[:, same] = noise_va[:, same]
    ca = truth.a[capture_tick] + noise_a
    cb = truth.b[capture_tick] + noise_b
    cva = truth.va[capture_tick] + noise_va
    cvb = truth.vb[capture_tick] + noise_vb
    arrived = _arrivals(spec, m, p, seed)

    ticks = np.arange(n)
    est = PartMotion(np.empty_like(truth.a), np.empty_like(truth.b), np.empty_like(truth.va), np.empty_like(truth.vb))
    age = np.empty((n, p))
    for j in range(p):
        got = np.flatnonzero(arrived[:, j])  # capture indices of part j that reach the controller
        # the latest capture that has arrived by tick k (capture 0 stands in until then)
        idx = got[np.maximum(np.searchsorted(arrive_tick[got], ticks, side="right") - 1, 0)]
        age[:, j] = (ticks - capture_tick[idx]) * dt
        ahead = age[:, j][:, None] if spec.prediction == "extrapolate" else 0.0
        est.a[:, j] = ca[idx, j] + ahead * cva[idx, j]
        est.b[:, j] = cb[idx, j] + ahead * cvb[idx, j]
        est.va[:, j], est.vb[:, j] = cva[idx, j], cvb[idx, j]
    return est, age


def _arrivals(spec: SensorSpec, m: int, p: int, seed: int) -> NDArray[np.bool_]:
    """(m, p): does capture i of part j arrive? Bursts of dropout_updates lost updates start with
    probability dropout_probability at each update outside a burst; capture 0 always arrives."""
    arrived = np.ones((m, p), dtype=bool)
    if spec.dropout_probability == 0:
        return arrived
    u = rng(seed, "dropouts").random((m, p))
    left = np.zeros(p, dtype=int)  # updates left in the current burst, per part
    for i in range(1, m):
        start = (left == 0) & (u[i] < spec.dropout_probability)
        left[start] = spec.dropout_updates
        arrived[i] = left == 0
        left = np.maximum(left - 1, 0)
    return arrived


def joint_noise(spec: SensorSpec, n: int, seed: int) -> tuple[F64, F64] | None:
    """Per-tick noise on q and qd (N, 7) each, or None when the encoders are exact."""
    if spec.joint_position_noise_rad == 0 and spec.joint_velocity_noise_rad_s == 0:
        return None
    g = rng(seed, "joints")
    return (g.standard_normal((n, 7)) * spec.joint_position_noise_rad,
            g.standard_normal((n, 7)) * spec.joint_velocity_noise_rad_s)
