"""Action shield: project each UAV's action onto moves that keep constraints 6c-6e.

A learned deterministic policy meets the simulator's constraint rules (clip at the boundary,
refuse a move into a safe zone, penalty epsilon per violation) as a knife-edge: at x = L an
action with a_x = +0.01 is a full violation, and a refused move leaves the UAV where it was, so
the same action is refused again every slot (docs/learners.md, "Why a shield"). The shield is
the policy-side answer from safe RL (Alshiekh et al. 2018, "Safe reinforcement learning via
shielding"): it uses the scenario's known map (the area and the obstacles, the same knowledge
the `nearest` baseline uses) to change an unsafe action into the nearest safe one before the
simulator sees it. The simulator and its rules are untouched: a shielded action is an ordinary
action, logged as executed, and every violation it still causes is penalised as before.

Rules, per UAV (vectorised over E and N; K obstacles loop, K is a handful):
  1. clip to the unit disc (the simulator's first step, so the shield's output is a fixed point);
  2. walls (6c/6d): clamp each component so the move ends inside [0, L];
  3. obstacles (6e): a move whose end lies in a safe zone (distance < radius + phi) stops at
     the zone's edge and slides the rest of the way along the tangent there;
  4. the result is rounded to float32 (what the log records) and checked
     with the simulator's own `move_uavs`; a UAV whose shielded move would still break a rule
     (a later rule undid an earlier one, e.g. a zone next to a wall) tries 0.5, 0.25 and 0.1 of
     it, then hovers, which is always safe from a safe position. Non-finite actions hover.
For 6b (UAV-UAV distance psi) a UAV cannot know the others' simultaneous moves, so the shield
uses a rule each UAV can apply from positions alone: UAV i's move must end at least psi / 2 on
its own side of the perpendicular bisector between it and UAV j (a half-plane). If both UAVs
keep their half-planes, they end at least psi apart; hovering always keeps it (they are at least
psi apart now). The rule binds only for UAVs closer than psi + 2 v_max dt, and is applied
before the walls and obstacles (the final check falls back to hovering if a later rule undid it).
"""

from __future__ import annotations

import numpy as np

from pfdrl_cli.sim.physics import C_6C_X_BOUNDARY, C_6D_Y_BOUNDARY, C_6E_OBSTACLE, clip_unit_disc, move_uavs
from pfdrl_cli.sim.scenario import Scenario

SHIELDS = ("map", "off")

# Safety margins: the shielded move ends this far inside the area / outside a safe zone, so the
# float32 rounding of the action (|error| <= 6e-8 of v_max * dt) never crosses a boundary.
_WALL_MARGIN = 1e-6  # action units (1e-5 m at 10 m per slot)
_ZONE_MARGIN_M = 1e-3
_FALLBACK_SCALES = (0.5, 0.25, 0.1)


def shield_actions(uav_xy: np.ndarray, action: np.ndarray, sc: Scenario) -> np.ndarray:
    """uav_xy [E, N, 2] metres, action [E, N, 2] -> float32 action [E, N, 2] keeping 6c-6e."""
    step_m = sc.uav_speed_max_mps * sc.slot_s
    a = np.asarray(action, dtype=np.float64)
    a = clip_unit_disc(np.where(np.isfinite(a).all(axis=-1, keepdims=True), a, 0.0))  # NaN / inf: hover
    a, keeps_6b = _keep_half_planes(uav_xy, a, sc.psi_m, step_m)
    a = _clamp_to_area(uav_xy, a, sc.area_m, step_m)
    if sc.obstacles:
        a = _slide_along_zones(uav_xy, a, sc, step_m)
        a = _clamp_to_area(uav_xy, a, sc.area_m, step_m)
    out = a.astype(np.float32)
    unsafe = _unsafe(uav_xy, out, sc, keeps_6b)
    for scale in _FALLBACK_SCALES:  # a later rule undid an earlier one: try shorter moves, then hover
        if not unsafe.any():
            break
        shorter = np.where(unsafe[..., None], out * np.float32(scale), out)
        out = np.where((unsafe & ~_unsafe(uav_xy, shorter, sc, keeps_6b))[..., None], shorter, out)
        unsafe = _unsafe(uav_xy, out, sc, keeps_6b)
    out[unsafe] = 0.0
    return out


def _unsafe(uav_xy: np.ndarray, out: np.ndarray, sc: Scenario, keeps_6b) -> np.ndarray:
    """[E, N] True where the float32 action breaks 6c-6e (the simulator's check) or a half-plane."""
    _, flags = move_uavs(uav_xy, out, sc)
    bad = flags[..., [C_6C_X_BOUNDARY, C_6D_Y_BOUNDARY, C_6E_OBSTACLE]].any(axis=-1)
    return bad | ~keeps_6b(out.astype(np.float64)) | ~np.isfinite(out).all(axis=-1)


def _keep_half_planes(uav_xy: np.ndarray, a: np.ndarray, psi_m: float, step_m: float):
    """Project each UAV's move into its half-planes n_ij . d_i >= (psi - D_ij) / 2 (metres).

    n_ij = unit(p_i - p_j), D_ij = |p_i - p_j|. Returns the projected actions and a checker
    a -> [E, N] bool telling whether every half-plane holds (with float32-safe slack).
    """
    N = uav_xy.shape[1]
    if psi_m <= 0.0 or N == 1:  # 6b cannot break
        return a, lambda b: np.ones(b.shape[:2], dtype=bool)
    rel = uav_xy[:, :, None, :] - uav_xy[:, None, :, :]  # [E, N, N, 2] p_i - p_j
    D = np.linalg.norm(rel, axis=-1)  # [E, N, N]
    eye = np.eye(N, dtype=bool)
    normal = rel / np.where(eye, 1.0, np.maximum(D, 1e-12))[..., None]
    # Coincident UAVs (only from an invalid start): the lower index is sent one way, the higher
    # the other, so the pair separates instead of both hovering forever.
    same = (D < 1e-9) & ~eye
    if same.any():
        lower = np.triu(np.ones((N, N), dtype=bool), 1)  # i < j
        sign = np.where(lower, 1.0, -1.0)[None, :, :, None]
        normal = np.where(same[..., None], sign * np.array([1.0, 0.0]), normal)
    need = np.where(eye, -1e9, (psi_m - D) / 2.0 + _ZONE_MARGIN_M)  # metres along n_ij (self: never binds)
    binding = need > -step_m  # a move of at most step_m can break only these
    a = a.copy()
    if binding.any():
        for j in range(N):  # N is small; each pass vectorised over E and i
            d = a * step_m
            short = np.sum(d * normal[:, :, j], axis=-1) - need[:, :, j]  # < 0: breaks half-plane j
            fix = binding[:, :, j] & (short < 0)
            a = np.where(fix[..., None], a - (short / step_m)[..., None] * normal[:, :, j], a)
        a = clip_unit_disc(a)

    def keeps(b: np.ndarray) -> np.ndarray:
        proj = np.einsum("enjc,enc->enj", normal, b * step_m)
        return np.all(~binding | (proj >= need - _ZONE_MARGIN_M / 2), axis=-1)

    return a, keeps


def _clamp_to_area(uav_xy: np.ndarray, a: np.ndarray, area_m: float, step_m: float) -> np.ndarray:
    """Clamp a so that uav_xy + a * step_m stays in [0, L]^2 (with a float32-safe margin)."""
    lo = np.minimum(-uav_xy / step_m + _WALL_MARGIN, 0.0)  # <= 0: a UAV in the area may always hover
    hi = np.maximum((area_m - uav_xy) / step_m - _WALL_MARGIN, 0.0)
    return np.clip(a, lo, hi)


def _slide_along_zones(uav_xy: np.ndarray, a: np.ndarray, sc: Scenario, step_m: float) -> np.ndarray:
    """Stop a move at a safe zone's edge and slide the remainder along the edge's tangent."""
    for x, y, radius in sc.obstacles:
        R = radius + sc.phi_m + _ZONE_MARGIN_M
        p = uav_xy - np.array([x, y])  # [E, N, 2] relative to the centre
        d = a * step_m  # the move in metres
        end = p + d
        inside = np.sum(end * end, axis=-1) < R * R
        if not inside.any():
            continue
        # First t in [0, 1] with |p + t d| = R: the smaller root of |d|^2 t^2 + 2 p.d t + |p|^2 - R^2.
        dd = np.maximum(np.sum(d * d, axis=-1), 1e-12)
        pd = np.sum(p * d, axis=-1)
        pp = np.sum(p * p, axis=-1)
        disc = np.maximum(pd * pd - dd * (pp - R * R), 0.0)
        # the smaller root (-pd - sqrt(disc)) / dd, in the form without cancellation near the edge
        t = np.clip((pp - R * R) / np.maximum(-pd + np.sqrt(disc), 1e-12), 0.0, 1.0)
        edge = p + t[..., None] * d
        normal = edge / np.maximum(np.linalg.norm(edge, axis=-1, keepdims=True), 1e-12)
        rest = (1.0 - t)[..., None] * d
        # drop only the inward part of the rest (moving out of the zone is always allowed)
        tangent = rest - np.minimum(np.sum(rest * normal, axis=-1, keepdims=True), 0.0) * normal
        slid = (edge + tangent - p) / step_m  # |slid| <= |a|: a shortened move plus a projection
        a = np.where(inside[..., None], slid, a)
    return a


def shielded(policy, sc: Scenario):
    """Wrap `policy(obs [E, N, obs_dim], t) -> action` so its actions pass `shield_actions`.

    The UAV positions come from the observation's first two entries (o_n starts with P_n,
    section III-A-1), decoded to metres; the decoding error (~1e-13 m) is far below the margins.
    """

    def run(obs: np.ndarray, t: int) -> np.ndarray:
        own_xy = (np.asarray(obs[:, :, :2], dtype=np.float64) + 1.0) * (sc.area_m / 2.0)
        return shield_actions(own_xy, policy(obs, t), sc)

    return run
