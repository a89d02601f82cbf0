"""Agents: who is on the road, and their simulated tracks over the recorded window.

Vehicles, buses, motorcyclists and cyclists are sampled on the vehicle routes (the AV and the
focal seed first, spaced apart, some with a lane change) and driven by :mod:`.driver`;
pedestrians walk (:mod:`.pedestrians`); parked vehicles and static objects stand beside the
road. Fragment tracks get a random visible window.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from decamp.constants import DT, DYNAMIC_OBJECT_TYPES, TOTAL_STEPS, ObjectType
from decamp.data.synthetic.arrays import BoolArray, FloatArray, IntArray, StrArray
from decamp.data.synthetic.constants import (
    ACCEL_RANGE,
    ANCHOR_END_MARGIN_M,
    ANCHOR_TRIES,
    AV_SPEED_RANGE,
    BURN_IN_STEPS,
    BUS_SPEED_RANGE,
    CORRIDOR_MARGIN_M,
    CYCLIST_COUNT_RANGE,
    CYCLIST_EDGE_CLEARANCE_M,
    CYCLIST_SPEED_RANGE,
    ENTRY_BACKLOG_M,
    HALF_SIZE_M,
    HEADWAY_RANGE_S,
    INITIAL_SPEED_SHARE,
    LANE_CHANGE_CLEARANCE_M,
    LANE_CHANGE_LENGTH_RANGE_M,
    MIN_GAP_M,
    MIN_TRACK_STEPS,
    P_BACKLOG,
    P_BUS,
    P_CYCLIST_ON_BIKE_LANE,
    P_FRAGMENT_DYNAMIC,
    P_FRAGMENT_STATIC,
    P_LANE_CHANGE,
    P_MOTORCYCLIST,
    PARKED_COUNT_RANGE,
    PARKED_OFFSET_M,
    SIM_DT,
    SIM_STEPS,
    SPEED_CHANGE_RATIO,
    SPEED_RAMP_S,
    STATIC_COUNT_RANGE,
    STATIC_OFFSET_RANGE_M,
    STATIC_TYPE_WEIGHTS,
    STATIC_TYPES,
    STOP_LINE_SETBACK_M,
    VEHICLE_COUNT_RANGE,
    VEHICLE_SPEED_RANGE,
)
from decamp.data.synthetic.driver import Followers, follower_pose, run_idm
from decamp.data.synthetic.pedestrians import motion_heading, sample_pedestrians
from decamp.data.synthetic.roads import Road
from decamp.data.synthetic.routes import Routes, pedestrian_routes, pose, vehicle_routes


@dataclass(frozen=True)
class Agents:
    """Every agent over the TOTAL_STEPS recorded steps (local frame).

    Attributes:
        position: (A, T, 2); heading: (A, T); velocity: (A, T, 2) (d position / dt);
        valid: (A, T) observed; object_type: (A,) av2 type values; dynamic: (A,) may move;
        vehicle: (A,) a moving vehicle (focal preference); av: index of the AV.
    """

    position: FloatArray
    heading: FloatArray
    velocity: FloatArray
    valid: BoolArray
    object_type: StrArray
    dynamic: BoolArray
    vehicle: BoolArray
    av: int


def simulate(rng: np.random.Generator, road: Road) -> Agents:
    """Sample every agent, simulate, and return the recorded tracks (local frame)."""
    vroutes = vehicle_routes(road)
    proutes = pedestrian_routes(road)
    peds = sample_pedestrians(rng, proutes)
    followers = _sample_followers(rng, road, vroutes)
    f_s = run_idm(rng, vroutes, followers, peds)  # (F, T)
    f_xy, f_head = follower_pose(vroutes, followers, f_s)
    f_valid = (f_s >= 0.0) & (f_s <= vroutes.length[followers.route][:, None])
    f_valid |= followers.anchored[:, None]
    rec = slice(BURN_IN_STEPS, None)
    p_s = peds.s[rec].T
    p_valid = (p_s >= 0.0) & (proutes.length[peds.route][:, None] >= p_s)
    s_xy, s_head, s_type = _statics(rng, road)
    F, Pd = len(f_head), len(peds.route)
    position = np.concatenate([f_xy, peds.xy[rec].transpose(1, 0, 2), s_xy])
    velocity = np.gradient(position, DT, axis=1)
    p_head = motion_heading(peds.heading[rec].T, velocity[F : F + Pd])
    object_type = np.concatenate([followers.object_type, np.full(Pd, "pedestrian"), s_type])
    A = len(object_type)
    window = _fragment_windows(rng, object_type, followers.anchored)
    valid = np.concatenate([f_valid, p_valid, np.ones(s_head.shape, dtype=bool)]) & window
    parked = np.arange(A) >= F + Pd
    dynamic = np.isin(object_type, [t.value for t in DYNAMIC_OBJECT_TYPES]) & ~parked
    return Agents(
        position=position,
        heading=np.concatenate([f_head, p_head, s_head]),
        velocity=velocity,
        valid=valid,
        object_type=object_type,
        dynamic=dynamic,
        vehicle=dynamic & (object_type == ObjectType.VEHICLE.value),
        av=0,
    )


def _sample_followers(rng: np.random.Generator, road: Road, routes: Routes) -> Followers:
    """AV, focal seed, vehicles (some buses and motorcyclists) and cyclists, spaced apart."""
    sim_time = SIM_STEPS * SIM_DT
    lane_width = road.arms[0].lane_width
    car = ~routes.bike
    car_routes = np.flatnonzero(car)
    bike_routes = np.flatnonzero(~car)
    # Anchors (AV, focal seed): ANCHOR_TRIES candidates each, that stay on their route.
    a_route = car_routes[rng.integers(len(car_routes), size=(2, ANCHOR_TRIES))]
    a_v0 = np.stack(
        [
            rng.uniform(*AV_SPEED_RANGE, ANCHOR_TRIES),
            rng.uniform(*VEHICLE_SPEED_RANGE, ANCHOR_TRIES),
        ]
    )
    room = routes.length[a_route] - ANCHOR_END_MARGIN_M
    a_v0 = np.minimum(a_v0, room / sim_time)
    latest = np.maximum(room - a_v0 * sim_time, 0.0)
    latest[1] = np.minimum(latest[1], routes.entry[a_route[1]])  # focal: a turn choice ahead
    a_s0 = rng.random((2, ANCHOR_TRIES)) * latest
    # Vehicles and cyclists.
    n_veh = int(rng.integers(*VEHICLE_COUNT_RANGE, endpoint=True))
    n_cyc = int(rng.integers(*CYCLIST_COUNT_RANGE, endpoint=True))
    kind = rng.random(n_veh)
    v_type = np.where(
        kind < P_BUS,
        ObjectType.BUS.value,
        np.where(kind < P_BUS + P_MOTORCYCLIST, ObjectType.MOTORCYCLIST.value, "vehicle"),
    )
    v_route = car_routes[rng.integers(len(car_routes), size=n_veh)]
    v_v0 = np.where(
        v_type == ObjectType.BUS.value,
        rng.uniform(*BUS_SPEED_RANGE, n_veh),
        rng.uniform(*VEHICLE_SPEED_RANGE, n_veh),
    )
    on_bike = (rng.random(n_cyc) < P_CYCLIST_ON_BIKE_LANE) & (len(bike_routes) > 0)
    pick = rng.random(n_cyc)
    c_route = np.where(
        on_bike,
        bike_routes[(pick * len(bike_routes)).astype(np.int64)] if len(bike_routes) else 0,
        car_routes[(pick * len(car_routes)).astype(np.int64)],
    )
    route = np.concatenate([a_route.reshape(-1), v_route, c_route])
    n_anchor = 2 * ANCHOR_TRIES
    s0 = np.concatenate([a_s0.reshape(-1), _start_positions(rng, routes.length[route[n_anchor:]])])
    v0 = np.concatenate([a_v0.reshape(-1), v_v0, rng.uniform(*CYCLIST_SPEED_RANGE, n_cyc)])
    otype = np.concatenate([np.full(n_anchor, "vehicle"), v_type, np.full(n_cyc, "cyclist")])
    half = np.array([HALF_SIZE_M[ObjectType(t)] for t in otype])
    cyclist_on_car_lane = np.concatenate([np.zeros(n_anchor + n_veh, dtype=bool), ~on_bike])
    bias = cyclist_on_car_lane * (CYCLIST_EDGE_CLEARANCE_M - lane_width / 2.0)
    zero = np.zeros_like(s0)
    xy, head = pose(routes, route, s0, bias, zero)
    keep = _spaced(xy, head, half[:, 0], half[:, 1], ANCHOR_TRIES)
    F = len(keep)
    route, s0, v0, otype, half, bias = (
        route[keep],
        s0[keep],
        v0[keep],
        otype[keep],
        half[keep],
        bias[keep],
    )
    anchored = np.arange(F) < 2
    # Desired-speed schedule: one smooth change at a random time (anchors only slow down).
    ratio = rng.uniform(*SPEED_CHANGE_RATIO, F)
    ratio = np.where(anchored, np.minimum(ratio, 1.0), ratio)
    t = np.arange(SIM_STEPS)[:, None] * SIM_DT
    ramp = np.clip((t - rng.uniform(0.0, sim_time, F)) / SPEED_RAMP_S, 0.0, 1.0)
    v0_sched = v0 * (1.0 + (ratio - 1.0) * ramp)
    # Lane changes on vehicle lanes: into the route's lane before the intersection (start in
    # the neighbour), or out of it after.
    change = (rng.random(F) < P_LANE_CHANGE) & (otype != ObjectType.CYCLIST.value)
    coins = rng.random((2, F)) < 0.5
    r = route
    lc_length = rng.uniform(*LANE_CHANGE_LENGTH_RANGE_M, F)
    latest_in = routes.entry[r] - STOP_LINE_SETBACK_M - LANE_CHANGE_CLEARANCE_M[0]
    end_in = np.minimum(s0 + lc_length + rng.random(F) * v0 * sim_time / 2.0, latest_in)
    room_in = end_in - lc_length > s0 - lc_length / 2.0  # visible at least half-way
    side_in = room_in * _side(routes.lc_left_in[r], routes.lc_right_in[r], coins[0])
    side_out = _side(routes.lc_left_out[r], routes.lc_right_out[r], coins[0])
    use_in = (side_in != 0.0) & ((side_out == 0.0) | coins[1])
    side_in = change * use_in * side_in
    side_out = change * ~use_in * side_out
    start_out = routes.exit_[r] + rng.uniform(*LANE_CHANGE_CLEARANCE_M, F)
    has_in = side_in != 0.0
    return Followers(
        route=route,
        s0=s0,
        v_init=v0 * rng.uniform(*INITIAL_SPEED_SHARE, F),
        v0=v0_sched,
        accel=rng.uniform(*ACCEL_RANGE, F),
        headway=rng.uniform(*HEADWAY_RANGE_S, F),
        half_len=half[:, 0],
        half_wid=half[:, 1],
        object_type=otype,
        lat0=bias + lane_width * side_in,
        lat_delta=lane_width * (side_out - side_in),
        lc_start=np.where(has_in, end_in - lc_length, start_out),
        lc_length=lc_length,
        anchored=anchored,
    )


def _side(left_ok: BoolArray, right_ok: BoolArray, prefer_left: BoolArray) -> FloatArray:
    """(N,) +1 (left), -1 (right) or 0 (no lane there): a side with a lane, by preference."""
    return np.where(left_ok & (~right_ok | prefer_left), 1.0, np.where(right_ok, -1.0, 0.0))


def _start_positions(rng: np.random.Generator, length: FloatArray) -> FloatArray:
    """(N,) start arc lengths: on the route, or (P_BACKLOG) before it, to enter later."""
    u = rng.random(len(length))
    backlog = rng.random(len(length)) < P_BACKLOG
    return np.where(backlog, -ENTRY_BACKLOG_M * u, u * length)


def _spaced(
    xy: FloatArray, head: FloatArray, half_len: FloatArray, half_wid: FloatArray, tries: int
) -> IntArray:
    """Indices of candidates kept so that no two footprints (plus a gap) overlap.

    Candidates are [AV tries (``tries``), focal tries (``tries``), others]. The AV is the
    first try; the focal seed the first of its tries clear of the AV; any other candidate is
    kept when clear of both and of every earlier candidate (a vectorised, slightly strict
    rule: dropped candidates still count).

    Returns:
        (F,) indices: AV, focal seed, then the kept others in order.
    """
    N = len(xy)
    rel = xy[None, :, :] - xy[:, None, :]
    c, s = np.cos(head)[:, None], np.sin(head)[:, None]
    along = np.abs(rel[..., 0] * c + rel[..., 1] * s)
    lat = np.abs(rel[..., 1] * c - rel[..., 0] * s)
    clash = (along < half_len[:, None] + half_len[None, :] + MIN_GAP_M) & (
        lat < half_wid[:, None] + half_wid[None, :] + CORRIDOR_MARGIN_M
    )
    clash = clash | clash.T
    focal_tries = np.arange(tries, 2 * tries)
    clear = ~clash[0, focal_tries]
    focal = int(focal_tries[int(np.argmax(clear))])
    others = np.arange(2 * tries, N)
    earlier = np.tril(clash[np.ix_(others, others)], k=-1).any(axis=1)
    blocked = clash[0, others] | clash[focal, others] | earlier
    return np.concatenate([[0, focal], others[~blocked]]).astype(np.int64)


def _statics(rng: np.random.Generator, road: Road) -> tuple[FloatArray, FloatArray, StrArray]:
    """Parked vehicles and static objects beside the road: (S, T, 2), (S, T), (S,) types."""
    n_parked = int(rng.integers(*PARKED_COUNT_RANGE, endpoint=True))
    n_static = int(rng.integers(*STATIC_COUNT_RANGE, endpoint=True))
    S = n_parked + n_static
    parked = np.arange(S) < n_parked
    arm = rng.integers(len(road.arms), size=S)
    length = np.array([len(a.ref) for a in road.arms])
    first = np.concatenate([[0], np.cumsum(length)[:-1]])
    ref = np.concatenate([a.ref for a in road.arms])  # all arms' grids, one after another
    normal = np.concatenate([a.normal for a in road.arms])
    along = np.concatenate([a.heading for a in road.arms])
    u = first[arm] + (rng.random(S) * (length[arm] - 1)).astype(np.int64)
    side = np.where(rng.random(S) < 0.5, 1.0, -1.0)
    paved = np.array([a.paved_half_width for a in road.arms])[arm]
    extra = np.where(
        parked,
        PARKED_OFFSET_M + HALF_SIZE_M[ObjectType.VEHICLE][1],
        rng.uniform(*STATIC_OFFSET_RANGE_M, S),
    )
    xy = ref[u] + ((paved + extra) * side)[:, None] * normal[u]
    # Parked cars face their side's travel direction (right-hand traffic); the rest at random.
    heading = np.where(parked, along[u] + (side > 0) * np.pi, rng.uniform(-np.pi, np.pi, S))
    types = rng.choice([t.value for t in STATIC_TYPES], size=S, p=STATIC_TYPE_WEIGHTS)
    types = np.where(parked, ObjectType.VEHICLE.value, types)
    return (
        np.repeat(xy[:, None, :], TOTAL_STEPS, axis=1),
        np.repeat(heading[:, None], TOTAL_STEPS, axis=1),
        types,
    )


def _fragment_windows(
    rng: np.random.Generator, object_type: StrArray, anchored: BoolArray
) -> BoolArray:
    """(A, T) a random visible window for fragment tracks, all-True otherwise."""
    A = len(object_type)
    is_static = np.isin(object_type, [t.value for t in STATIC_TYPES])
    fragment = rng.random(A) < np.where(is_static, P_FRAGMENT_STATIC, P_FRAGMENT_DYNAMIC)
    fragment[: len(anchored)] &= ~anchored
    span = rng.integers(MIN_TRACK_STEPS, TOTAL_STEPS, size=A)
    start = (rng.random(A) * (TOTAL_STEPS - span + 1)).astype(np.int64)
    t = np.arange(TOTAL_STEPS)[None, :]
    return ((t >= start[:, None]) & (t < (start + span)[:, None])) | ~fragment[:, None]
