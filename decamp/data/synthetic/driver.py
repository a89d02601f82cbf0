"""The driver model: lane-bound agents (followers) under IDM car-following on their routes.

Each follower keeps a lateral offset from its route (a lane change, or none); every
``LEADER_EVERY`` simulation steps a corridor search finds the nearest agent ahead (or a red
light's stop line), and the gap is integrated in between. The one Python loop is over the
coarse ``SIM_DT`` steps, vectorised over agents; the 10 Hz tracks are the exact
constant-acceleration interpolation of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from decamp.constants import DT, ObjectType
from decamp.data.synthetic.arrays import BoolArray, FloatArray, IntArray, StrArray, scalar
from decamp.data.synthetic.constants import (
    BIG_GAP_M,
    BURN_IN_STEPS,
    COMFORT_DECEL,
    CORRIDOR_MARGIN_M,
    FINE_STEPS,
    GAP_FLOOR_M,
    GREEN_PHASE_RANGE_S,
    HALF_SIZE_M,
    HEAD_ON_COS,
    LEADER_EVERY,
    LEADER_LOOKAHEAD_M,
    LIGHT_GROUPS,
    MAX_DECEL,
    MIN_GAP_M,
    P_UNSIGNALISED,
    SIM_DT,
    SIM_STEPS,
    STOP_LINE_SETBACK_M,
    SUBSTEPS,
)
from decamp.data.synthetic.pedestrians import Pedestrians
from decamp.data.synthetic.routes import Routes, pose

_SMOOTHSTEP = (3.0, 2.0, 6.0)  # x²(3 − 2x), derivative 6x(1 − x)

# The operands of the simulation loop as 0-d arrays (:func:`.arrays.scalar`): the same values.
_ZERO, _ONE, _I = scalar(0.0), scalar(1.0), scalar(1j)
_ZERO_INDEX = scalar(0)
_SMOOTH_A, _SMOOTH_B = scalar(_SMOOTHSTEP[0]), scalar(_SMOOTHSTEP[1])
_DT, _HALF_DT = scalar(SIM_DT), scalar(0.5 * SIM_DT)
_MIN_GAP, _GAP_FLOOR, _MIN_ACC = scalar(MIN_GAP_M), scalar(GAP_FLOOR_M), scalar(-MAX_DECEL)
_BIG_GAP, _LOOKAHEAD, _HEAD_ON = scalar(BIG_GAP_M), scalar(LEADER_LOOKAHEAD_M), scalar(HEAD_ON_COS)

#: Recorded steps (from the simulation start): the simulation step of each, and the time into it.
_FINE = np.arange(BURN_IN_STEPS, FINE_STEPS)
_FINE_STEP = _FINE // SUBSTEPS
_FINE_H = (_FINE % SUBSTEPS) * DT


@dataclass(frozen=True)
class Followers:
    """Lane-bound agents under IDM, (F,) each; index 0 is the AV, 1 the focal seed.

    The lateral offset from the route is ``lat0 + lat_delta * smoothstep((s - lc_start) /
    lc_length)``: a lane change (or none, ``lat_delta = 0``) plus a constant bias.
    """

    route: IntArray
    s0: FloatArray
    v_init: FloatArray
    v0: FloatArray  # (SIM_STEPS, F) desired-speed schedule
    accel: FloatArray
    headway: FloatArray
    half_len: FloatArray
    half_wid: FloatArray
    object_type: StrArray
    lat0: FloatArray
    lat_delta: FloatArray
    lc_start: FloatArray
    lc_length: FloatArray
    anchored: BoolArray


def _lateral(f: Followers, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Lateral offset (m) and its slope d/ds of followers at arc lengths ``s`` (F, ...)."""
    shape = (-1,) + (1,) * (s.ndim - 1)
    length = f.lc_length.reshape(shape)
    x = np.minimum(np.maximum((s - f.lc_start.reshape(shape)) / length, 0.0), 1.0)
    a, b, c = _SMOOTHSTEP
    delta = f.lat_delta.reshape(shape)
    return f.lat0.reshape(shape) + delta * x * x * (a - b * x), delta * c * x * (1.0 - x) / length


def follower_pose(routes: Routes, f: Followers, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(F, ...) arc lengths → (F, ..., 2) positions, (F, ...) headings."""
    lateral, slope = _lateral(f, s)
    route = np.broadcast_to(f.route.reshape((-1,) + (1,) * (s.ndim - 1)), s.shape)
    return pose(routes, route, s, lateral, slope)


def run_idm(
    rng: np.random.Generator, routes: Routes, f: Followers, peds: Pedestrians
) -> FloatArray:
    """IDM car-following on routes: a loop over SIM_STEPS, vectorised over agents.

    Every LEADER_EVERY steps (a reaction time) the corridor search finds each follower's
    leader (an agent ahead, or a red light's stop line); the gap is integrated in between.

    Returns:
        (F, TOTAL_STEPS) arc lengths at the recorded steps.
    """
    F = len(f.route)
    if rng.random() < P_UNSIGNALISED:
        red_steps = np.zeros((SIM_STEPS, F), dtype=bool)
    else:
        phase = rng.uniform(*GREEN_PHASE_RANGE_S) / SIM_DT
        offset = rng.uniform(0.0, LIGHT_GROUPS * phase)
        green = ((np.arange(SIM_STEPS) + offset) // phase).astype(np.int64) % LIGHT_GROUPS
        red_steps = green[:, None] != routes.light[f.route][None, :]
    stop_at = routes.entry[f.route] - STOP_LINE_SETBACK_M - f.half_len
    corridor = _Corridor.build(routes, f, peds)
    k_push = 1.0 / (2.0 * np.sqrt(f.accel * COMFORT_DECEL))
    two_b = 2.0 * COMFORT_DECEL
    accel, headway, v0 = f.accel, f.headway, f.v0
    # Step m writes row m + 1 of the histories (row 0: the start).
    s_hist = np.empty((SIM_STEPS + 1, F))
    v_hist = np.empty((SIM_STEPS + 1, F))
    s_hist[0], v_hist[0] = f.s0, f.v_init
    go = np.zeros(F, dtype=bool)
    was_red = np.zeros(F, dtype=bool)
    gap = np.full(F, BIG_GAP_M)
    lead = np.zeros(F)
    lead_dt = np.zeros(F)
    inv_v0 = np.zeros(F)
    for m in range(SIM_STEPS):
        s, v = s_hist[m], v_hist[m]
        if m % LEADER_EVERY == 0:
            gap, lead, v_cap = corridor.leaders(s, v, m * SUBSTEPS)
            red = red_steps[m]
            stop_gap = stop_at - s
            go = red & (go | (~was_red & (stop_gap * two_b < v * v)))  # too late to stop
            was_red = red
            stop = red & ~go & (stop_gap > _ZERO) & (stop_gap < gap)
            gap = np.where(stop, stop_gap, gap)
            lead = np.where(stop, _ZERO, lead)
            if m == 0:  # start no faster than the room ahead allows
                np.minimum(v, np.sqrt(two_b * np.maximum(gap - MIN_GAP_M, 0.0)), out=v)
            lead_dt = lead * _DT
            inv_v0 = 1.0 / np.minimum(v0[m], v_cap)
        x = v * inv_v0
        x *= x
        want = ((v - lead) * k_push + headway) * v
        inter = (np.maximum(want, _ZERO) + _MIN_GAP) / np.maximum(gap, _GAP_FLOOR)
        acc = accel * (_ONE - x * x - inter * inter)
        acc = np.minimum(np.maximum(acc, _MIN_ACC), accel)
        v_new = np.maximum(v + acc * _DT, _ZERO, out=v_hist[m + 1])
        ds = (v + v_new) * _HALF_DT
        np.add(s, ds, out=s_hist[m + 1])
        gap = gap + lead_dt - ds
    # Recorded steps: exact within each step (constant acceleration (v_{m+1} - v_m) / SIM_DT).
    m_of, h = _FINE_STEP, _FINE_H
    acc_eff = (v_hist[m_of + 1] - v_hist[m_of]) / SIM_DT
    rec = s_hist[m_of] + v_hist[m_of] * h[:, None] + 0.5 * acc_eff * (h * h)[:, None]
    return rec.T


@dataclass(frozen=True)
class _Corridor:
    """The corridor search of the IDM loop, in the complex plane (x + iy), (F,) followers.

    Obstacles are the followers and the moving pedestrians; per-follower route constants and
    every route segment's step and direction are gathered once so a pose costs a few
    operations.
    """

    zpoints: npt.NDArray[np.complex128]  # (R * P,) route points
    zstep: npt.NDArray[np.complex128]  # (R * P - 1,) point k + 1 - point k
    zunit: npt.NDArray[np.complex128]  # (R * P - 1,) zstep / |zstep| (padding: any value)
    v_safe: FloatArray  # (R * P,)
    base: IntArray  # (F,) first flat index of the follower's route
    inv_spacing: FloatArray  # (F,)
    last: IntArray  # (F,) last segment index
    lat0: FloatArray
    lat_delta: FloatArray
    lc_start: FloatArray
    inv_lc: FloatArray
    ped_z: npt.NDArray[np.complex128]  # (FINE_STEPS, Pm)
    ped_u: npt.NDArray[np.complex128]  # (FINE_STEPS, Pm) unit heading
    ped_speed: FloatArray  # (FINE_STEPS, Pm)
    # Follower-obstacle pairs (i, j), flattened row-major: contiguous arrays of F * O, no
    # broadcasting in the loop (numpy would run its inner loop once per row).
    pair_follower: IntArray  # (F * O,) i
    pair_obstacle: IntArray  # (F * O,) j
    len_sum: FloatArray  # (F * O,) summed half lengths
    wid_sum: FloatArray  # (F * O,) summed half widths plus margin; -1 for i == j (self)
    upper: BoolArray  # (F, F) j > i
    row_start: IntArray  # (F,) flat index of pair (i, 0)

    @staticmethod
    def build(routes: Routes, f: Followers, peds: Pedestrians) -> _Corridor:
        F = len(f.route)
        moving = np.flatnonzero(peds.moving)
        ped_len, ped_wid = HALF_SIZE_M[ObjectType.PEDESTRIAN]
        half_len = np.concatenate([f.half_len, np.full(len(moving), ped_len)])
        half_wid = np.concatenate([f.half_wid, np.full(len(moving), ped_wid)])
        wid_sum = f.half_wid[:, None] + half_wid[None, :] + CORRIDOR_MARGIN_M
        wid_sum[np.arange(F), np.arange(F)] = -1.0
        ped_xy = peds.xy[:, moving]
        n_obstacles = len(half_len)
        zpoints = routes.points[:, 0] + 1j * routes.points[:, 1]
        zstep = zpoints[1:] - zpoints[:-1]
        with np.errstate(invalid="ignore"):  # 0 / 0 on the padding past a route's end
            zunit = zstep / np.abs(zstep)
        return _Corridor(
            zpoints=zpoints,
            zstep=zstep,
            zunit=zunit,
            v_safe=routes.v_safe,
            base=f.route * routes.width,
            inv_spacing=1.0 / routes.spacing[f.route],
            last=routes.count[f.route] - 2,
            lat0=f.lat0,
            lat_delta=f.lat_delta,
            lc_start=f.lc_start,
            inv_lc=1.0 / f.lc_length,
            ped_z=ped_xy[..., 0] + 1j * ped_xy[..., 1],
            ped_u=np.exp(1j * peds.heading[:, moving]),
            ped_speed=peds.speed[:, moving],
            pair_follower=np.repeat(np.arange(F), n_obstacles),
            pair_obstacle=np.tile(np.arange(n_obstacles), F),
            len_sum=(f.half_len[:, None] + half_len[None, :]).reshape(-1),
            wid_sum=wid_sum.reshape(-1),
            upper=np.triu(np.ones((F, F), dtype=bool), k=1),
            row_start=np.arange(F) * n_obstacles,
        )

    def leaders(
        self, s: FloatArray, speed: FloatArray, fine: int
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Nearest agent ahead in each follower's corridor.

        Args:
            s: (F,) arc lengths; speed: (F,); fine: the recorded-rate step (pedestrians).

        Returns:
            (F,) bumper gap to the leader (BIG_GAP_M when none), its speed along the
            follower's heading, and the follower's curvature speed limit.
        """
        F = len(s)
        idx = s * self.inv_spacing
        i0 = np.minimum(np.maximum(idx.astype(np.int64), _ZERO_INDEX), self.last)
        frac = idx - i0
        flat = self.base + i0
        dz = self.zstep[flat]
        u = self.zunit[flat]  # the segment's direction
        x = np.minimum(np.maximum((s - self.lc_start) * self.inv_lc, _ZERO), _ONE)
        lateral = self.lat0 + self.lat_delta * x * x * (_SMOOTH_A - _SMOOTH_B * x)
        z = self.zpoints[flat] + frac * dz + _I * lateral * u
        i, o = self.pair_follower, self.pair_obstacle
        back = np.conj(u)[i]
        rel = (np.concatenate([z, self.ped_z[fine]])[o] - z[i]) * back  # (F * O,)
        dcos = (np.concatenate([u, self.ped_u[fine]])[o] * back).real
        along = rel.real
        ok = (along > _ZERO) & (np.abs(rel.imag) < self.wid_sum) & (dcos > _HEAD_ON)
        # Two followers each ahead of the other (crossing paths): the earlier one goes first.
        mine = ok.reshape(F, -1)[:, :F]
        mine &= ~(mine.T & self.upper)
        gap = np.where(ok, along - self.len_sum, _BIG_GAP)
        j = np.argmin(gap.reshape(F, -1), axis=1)
        pair = self.row_start + j
        g = gap[pair]
        seen = g < _LOOKAHEAD
        o_speed = np.concatenate([speed, self.ped_speed[fine]])
        lead = seen * np.maximum(o_speed[j] * dcos[pair], _ZERO)
        v_cap = self.v_safe[flat]
        return np.where(seen, g, _BIG_GAP), lead, v_cap
