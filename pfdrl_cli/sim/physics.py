"""The paper's system model as pure numpy functions over a leading batch-of-environments axis.

Shapes: E environments, N UAVs, M users, K obstacles. Positions are metres, horizontal (x, y);
every UAV flies at the fixed altitude H. Equation numbers are the paper's (section II).
No function here loops over E, N or M in Python; `associate` loops over its N * users_per_uav
greedy picks, each vectorised across environments.
"""

from __future__ import annotations

import numpy as np

from pfdrl_cli.sim.scenario import Scenario

# Index of each constraint in the per-UAV violation flags [E, N, 4].
C_6B_UAV_DISTANCE, C_6C_X_BOUNDARY, C_6D_Y_BOUNDARY, C_6E_OBSTACLE = range(4)


def initial_uav_xy(sc: Scenario) -> np.ndarray:
    """[N, 2] start positions: the four corners (the paper, section IV), then evenly on the edges."""
    L = sc.area_m
    corners = [(0.0, 0.0), (L, 0.0), (0.0, L), (L, L)]
    pts = corners[: sc.num_uavs]
    extra = sc.num_uavs - len(pts)
    for k in range(extra):  # walk the perimeter (length 4L) at evenly spaced arc positions
        s = 4 * L * (k + 0.5) / extra
        side, u = divmod(s, L)
        pts.append([(u, 0.0), (L, u), (L - u, L), (0.0, L - u)][int(side) % 4])
    return np.asarray(pts, dtype=np.float64)


def clip_unit_disc(action: np.ndarray) -> np.ndarray:
    """[E, N, 2] -> same, scaled so |a| <= 1 (no UAV exceeds v_max on a diagonal)."""
    norm = np.sqrt(np.sum(action * action, axis=-1, keepdims=True))
    return action / np.maximum(norm, 1.0)


def horizontal_distance(uav_xy: np.ndarray, user_xy: np.ndarray) -> np.ndarray:
    """Eq 1: d_{m,n} [E, M, N] from uav_xy [E, N, 2] and user_xy [E, M, 2]."""
    diff = user_xy[:, :, None, :] - uav_xy[:, None, :, :]
    return np.sqrt(np.sum(diff * diff, axis=-1))


def channel_gain(d_m: np.ndarray, altitude_m: float, rho0: float) -> np.ndarray:
    """Eq 2: g = rho0 / (H^2 + d^2), free-space LoS."""
    return rho0 / (altitude_m**2 + d_m * d_m)


def spectral_efficiency(gain: np.ndarray, user_power_w: float, noise_w: float) -> np.ndarray:
    """The log2(1 + P_u g / sigma^2) factor of eq 3, in bit/s/Hz."""
    return np.log2(1.0 + user_power_w * gain / noise_w)


def associate(gain: np.ndarray, users_per_uav: int) -> np.ndarray:
    """Greedy association on channel gain: served [E, M] = serving UAV index or -1.

    Repeatedly takes the (user, UAV) pair with the largest gain among unserved users and UAVs
    that still have capacity, so each UAV serves at most `users_per_uav` users, each user at most
    one UAV, nearest pairs first. Ties break on the lowest flat index (user-major), deterministic.
    """
    E, M, N = gain.shape
    served = np.full((E, M), -1, dtype=np.int64)
    load = np.zeros((E, N), dtype=np.int64)
    avail = gain.copy()
    rows = np.arange(E)
    for _ in range(min(M, N * users_per_uav)):
        flat = np.argmax(avail.reshape(E, M * N), axis=1)
        m, n = np.divmod(flat, N)
        ok = np.isfinite(avail[rows, m, n])  # False once an env has nothing left to pick
        served[rows[ok], m[ok]] = n[ok]
        load[rows[ok], n[ok]] += 1  # (e, n) pairs are unique per pick: one pick per env
        e_ok, m_ok, n_ok = rows[ok], m[ok], n[ok]
        avail[e_ok, m_ok, :] = -np.inf  # the user is taken
        now_full = load[e_ok, n_ok] >= users_per_uav
        avail[e_ok[now_full], :, n_ok[now_full]] = -np.inf  # a full UAV takes no more
    return served


def uav_rates(served: np.ndarray, se: np.ndarray, bandwidth_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq 3 with B shared equally: R_n [E, N] (sum over served users) and per-user rate [E, M].

    served [E, M], se [E, M, N] spectral efficiency. A UAV with k served users gives each B / k.
    """
    E, M, N = se.shape
    onehot = served[:, :, None] == np.arange(N)[None, None, :]  # [E, M, N]
    k = onehot.sum(axis=1)  # [E, N] users per UAV
    share_hz = bandwidth_hz / np.maximum(k, 1)  # B_m = B / k_n
    user_rate = np.sum(np.where(onehot, se * share_hz[:, None, :], 0.0), axis=2)  # [E, M]
    rate = np.sum(np.where(onehot, se, 0.0), axis=1) * share_hz  # [E, N]
    return rate, user_rate


def flight_energy_j(distance_m: np.ndarray, sc: Scenario) -> np.ndarray:
    """Eq 4: E^f = kappa v^2 with kappa = 0.5 M t and v = distance / slot length."""
    v = distance_m / sc.slot_s
    return sc.kappa * v * v


def compute_energy_j(rate_bps: np.ndarray, sc: Scenario) -> np.ndarray:
    """Eq 5: E^c = gamma_c C_n R_n f_c^2."""
    return sc.gamma_c * sc.cycles_per_bit * rate_bps * sc.cpu_hz**2


def move_uavs(uav_xy: np.ndarray, action: np.ndarray, sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """One slot of UAV motion with constraints 6b-6e. Returns (new_xy [E,N,2], flags [E,N,4] bool).

    Order and rules (docs/model.md):
      1. the action is clipped to the unit disc, the proposed move is a * v_max * dt;
      2. 6c / 6d: a proposal outside [0, L] in x / y is a violation and is clipped to the area;
      3. 6e: a (clipped) proposal inside an obstacle's safe zone (distance to the centre
         < radius + phi) is a violation and is refused: the UAV stays where it was;
      4. 6b: UAVs closer than psi after everyone moved are each in violation; moves stand.
    """
    a = clip_unit_disc(action)
    proposed = uav_xy + a * (sc.uav_speed_max_mps * sc.slot_s)
    flags = np.zeros(uav_xy.shape[:2] + (4,), dtype=bool)
    L = sc.area_m
    flags[..., C_6C_X_BOUNDARY] = (proposed[..., 0] < 0.0) | (proposed[..., 0] > L)
    flags[..., C_6D_Y_BOUNDARY] = (proposed[..., 1] < 0.0) | (proposed[..., 1] > L)
    proposed = np.clip(proposed, 0.0, L)
    if sc.obstacles:
        ob = np.asarray(sc.obstacles, dtype=np.float64)  # [K, 3]
        diff = proposed[:, :, None, :] - ob[None, None, :, :2]
        d2 = np.sum(diff * diff, axis=-1)  # [E, N, K]
        inside = np.any(d2 < (ob[:, 2] + sc.phi_m) ** 2, axis=-1)
        flags[..., C_6E_OBSTACLE] = inside
        proposed = np.where(inside[..., None], uav_xy, proposed)
    flags[..., C_6B_UAV_DISTANCE] = too_close(proposed, sc.psi_m)
    return proposed, flags


def too_close(uav_xy: np.ndarray, psi_m: float) -> np.ndarray:
    """6b: [E, N] True where a UAV is closer than psi to any other UAV."""
    N = uav_xy.shape[1]
    diff = uav_xy[:, :, None, :] - uav_xy[:, None, :, :]
    d2 = np.sum(diff * diff, axis=-1)  # [E, N, N]
    d2[:, np.arange(N), np.arange(N)] = np.inf
    return np.any(d2 < psi_m * psi_m, axis=-1)


def reflect(x: np.ndarray, L: float) -> np.ndarray:
    """Reflect coordinates into [0, L] (one bounce is enough: a step is far shorter than L)."""
    x = np.where(x < 0.0, -x, x)
    x = np.where(x > L, 2.0 * L - x, x)
    return np.clip(x, 0.0, L)


def move_users(user_xy: np.ndarray, angle: np.ndarray, speed_mps: np.ndarray, sc: Scenario) -> np.ndarray:
    """Random walk: [E, M, 2] moved by speed * dt in direction angle, reflecting at the boundary."""
    step = (speed_mps * sc.slot_s)[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    return reflect(user_xy + step, sc.area_m)


def reward(rate_bps: np.ndarray, energy_j: np.ndarray, violations: np.ndarray, sc: Scenario) -> np.ndarray:
    """Eq 7: r_n = (1/N) sum_n (R_n / R_max - E_n / e_max) - epsilon_n, [E, N].

    epsilon_n = penalty * (number of 6b-6e constraints UAV n broke this slot). With
    reward_sharing = "local" the sum is dropped and each UAV gets its own term (beyond the paper).
    """
    own = rate_bps / sc.rate_max_bps - energy_j / sc.energy_max_j
    if sc.reward_sharing == "team":
        own = np.broadcast_to(own.mean(axis=1, keepdims=True), own.shape)
    return own - sc.penalty * violations


def normalise(xy: np.ndarray, area_m: float) -> np.ndarray:
    """Metres in [0, L] -> [-1, 1] (the observation scaling of section III-A-1)."""
    return xy * (2.0 / area_m) - 1.0


def observation_index(num_uavs: int, num_users: int) -> np.ndarray:
    """[N, obs_dim] indices into the global state s = (UAV xy..., user xy...).

    o_n = (P_n, P_-n, U) (section III-A-1): own position first, the others in index order, then
    all users. Observations are gathers of the state, so a replay buffer stores s only once.
    """
    N, M = num_uavs, num_users
    rows = []
    for n in range(N):
        order = [n] + [j for j in range(N) if j != n]
        uav = np.array([[2 * j, 2 * j + 1] for j in order]).reshape(-1)
        rows.append(np.concatenate([uav, 2 * N + np.arange(2 * M)]))
    return np.stack(rows)


def global_state(uav_xy: np.ndarray, user_xy: np.ndarray, area_m: float) -> np.ndarray:
    """s [E, 2N + 2M]: all UAV then all user positions, normalised, without duplication."""
    E = uav_xy.shape[0]
    return np.concatenate([normalise(uav_xy, area_m).reshape(E, -1), normalise(user_xy, area_m).reshape(E, -1)], axis=1)
