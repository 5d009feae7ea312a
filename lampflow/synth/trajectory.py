"""A walking operator with a hand-held/backpack camera, and the ≈2 Hz pose sensor that tracks it.

Camera (OpenCV axes, DESIGN §2) carried at 1.5–1.8 m, looking 10–70° upwards,
along a route of waypoints: smoothed corners (Chaikin), walking speed ≈0.9 m/s
with smooth starts/stops, pauses at waypoints (the operator looks around), the
route walked back and forth when more frames are asked for. Head motion is a sum
of slow sinusoids (periods ≥ 5 s) so that the 2 Hz pose sensor, interpolated,
stays within about half a degree — as a real backpack rig (paper §4.3) — plus the
step sway and bob that it cannot follow.

Pose sensor (paper §3.4, Ω_D): ``T_W_D = T_W_C · T_D_C⁻¹`` sampled every 0.5 s on the
frame clock, corrupted by a slow random-walk drift (translation and yaw) and white
noise; the magnitudes are :data:`POSE_NOISE` (written to ground_truth/synth.yaml).
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from ..transforms import invert, make_pose

#: Pose-sensor noise model (metres, degrees, seconds).
POSE_NOISE = {
    "rate_hz": 2.0,
    "white_translation_m": 0.006,
    "white_rotation_deg": 0.12,
    "drift_translation_m_per_sqrt_s": 0.003,
    "drift_yaw_deg_per_sqrt_s": 0.03,
}

#: Sensor ← camera extrinsic T_D_C: the pose sensor (x forward, y left, z up, like an IMU/LiDAR
#: body frame) sits 12 cm above and 5 cm behind the camera, rotated by a few degrees.
def default_extrinsic() -> np.ndarray:
    R_D_C = Rotation.from_euler("xyz", [1.5, -2.0, 0.8], degrees=True).as_matrix() @ \
        np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return make_pose(R_D_C, [-0.05, 0.03, -0.12])


def _chaikin(P: np.ndarray, iters: int = 4) -> np.ndarray:
    for _ in range(iters):
        Q = 0.75 * P[:-1] + 0.25 * P[1:]
        R = 0.25 * P[:-1] + 0.75 * P[1:]
        P = np.vstack([P[:1], np.stack([Q, R], 1).reshape(-1, 2), P[-1:]])
    return P


def _smoothstep(x):
    x = np.clip(x, 0, 1)
    return x * x * (3 - 2 * x)


def walk(route, duration_s: float, rng, speed=0.9, dt=1.0 / 300.0):
    """Arc-length walk along the route: returns (t grid, xy (n,2), heading (n,), moving (n,) in [0,1])."""
    W = np.asarray([[x, y] for x, y, _ in route], float)
    pauses = [p for _, _, p in route]
    if len(W) == 1:
        W = np.vstack([W, W + [0.5, 0.0]])
        pauses = pauses + [0.0]
    t_all, xy_all, mv_all = [], [], []
    t_cur = 0.0
    forward = True
    while t_cur < duration_s + 1.0:
        legs = range(len(W) - 1) if forward else range(len(W) - 1, 0, -1)
        for k in legs:
            a, b = (W[k], W[k + 1]) if forward else (W[k], W[k - 1])
            pause = pauses[k]
            if pause > 0:
                n = int(pause / dt)
                t_all.append(t_cur + dt * np.arange(n))
                xy_all.append(np.repeat(a[None], n, 0))
                mv_all.append(np.zeros(n))
                t_cur += n * dt
            seg = np.vstack([a, b])
            L = float(np.linalg.norm(b - a))
            ta = 0.8
            T = L / speed + ta
            n = max(2, int(T / dt))
            tau = dt * np.arange(n)
            v = np.minimum(_smoothstep(tau / ta), _smoothstep((T - tau) / ta))
            s = np.cumsum(v)
            s = s / s[-1] * L
            xy_all.append(seg[0] + (seg[1] - seg[0]) * (s / max(L, 1e-9))[:, None])
            t_all.append(t_cur + tau)
            mv_all.append(v)
            t_cur += n * dt
            if t_cur > duration_s + 1.0:
                break
        forward = not forward
    t = np.concatenate(t_all)
    xy = np.concatenate(xy_all)
    mv = np.concatenate(mv_all)
    # round the corners: smooth the positions in time (σ 0.6 s) — turning while walking
    sig = 0.6 / dt
    xy = np.c_[gaussian_filter1d(xy[:, 0], sig, mode="nearest"), gaussian_filter1d(xy[:, 1], sig, mode="nearest")]
    vel = np.gradient(xy, dt, axis=0)
    spd = np.linalg.norm(vel, axis=1)
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    # hold the heading where the operator stands still
    last = heading[0]
    for i in range(len(heading)):
        if spd[i] < 0.05:
            heading[i] = last
        else:
            last = heading[i]
    heading = gaussian_filter1d(np.unwrap(heading), 0.5 / dt, mode="nearest")
    return t, xy, heading, gaussian_filter1d(mv, 0.7 / dt, mode="nearest")


class Trajectory:
    """Camera poses T_W_C(t) of a walk; evaluate at any times (s) with :meth:`poses`."""

    def __init__(self, route, duration_s: float, rng, z_floor: float = 0.0):
        self.t, self.xy, self.heading, self.moving = walk(route, duration_s, rng)
        self.z_floor = z_floor
        self.ph = rng.uniform(0, 2 * np.pi, 10)
        self.height = rng.uniform(1.58, 1.72)

    def poses(self, times) -> np.ndarray:
        """(n,4,4) T_W_C at ``times`` (s)."""
        times = np.asarray(times, float)
        x = np.interp(times, self.t, self.xy[:, 0])
        y = np.interp(times, self.t, self.xy[:, 1])
        head = np.interp(times, self.t, self.heading)
        mv = np.interp(times, self.t, self.moving)
        ph = self.ph
        still = 1.0 - mv
        # look around: wider sweeps when standing still
        yaw = head + np.radians((22 + 18 * still) * np.sin(2 * np.pi * times / 9.3 + ph[0])
                                + 6 * np.sin(2 * np.pi * times / 5.5 + ph[1]))
        pitch = np.radians(np.clip(40 + 22 * np.sin(2 * np.pi * times / 11.0 + ph[2])
                                   + 8 * np.sin(2 * np.pi * times / 5.3 + ph[3]), 11, 69))
        roll = np.radians(1.5 * np.sin(2 * np.pi * 0.9 * times + ph[4]) * mv + 1.0 * np.sin(2 * np.pi * times / 7.0 + ph[5]))
        z = self.z_floor + self.height + 0.06 * np.sin(2 * np.pi * times / 13.0 + ph[6]) \
            + 0.012 * mv * np.sin(2 * np.pi * 1.8 * times + ph[7])
        sway = 0.02 * mv * np.sin(2 * np.pi * 0.9 * times + ph[8])
        x = x - sway * np.sin(head)
        y = y + sway * np.cos(head)
        out = np.empty((len(times), 4, 4))
        for i in range(len(times)):
            cy_, sy_ = np.cos(yaw[i]), np.sin(yaw[i])
            cp, sp = np.cos(pitch[i]), np.sin(pitch[i])
            zc = np.array([cp * cy_, cp * sy_, sp])          # optical axis, pitched up
            xc = np.array([sy_, -cy_, 0.0])                  # image right
            yc = np.cross(zc, xc)                            # image down
            R = np.c_[xc, yc, zc] @ Rotation.from_rotvec([0, 0, roll[i]]).as_matrix()
            out[i] = make_pose(R, [x[i], y[i], z[i]])
        return out


def sensor_poses(traj: Trajectory, t_end: float, T_D_C: np.ndarray, rng, noise=POSE_NOISE):
    """Noisy pose-sensor samples T_W_D at ``noise['rate_hz']`` covering [0, t_end].

    Returns (times (m,), measured T_W_D (m,4,4), exact T_W_D (m,4,4)).
    """
    dt = 1.0 / noise["rate_hz"]
    times = dt * np.arange(int(np.ceil(t_end / dt)) + 1)
    T_C_D = invert(T_D_C)
    exact = np.array([T @ T_C_D for T in traj.poses(times)])
    m = len(times)
    drift_t = np.cumsum(rng.normal(0, noise["drift_translation_m_per_sqrt_s"] * np.sqrt(dt), (m, 3)), 0)
    drift_t[:, 2] *= 0.3                   # LiDAR-inertial height drifts less
    drift_yaw = np.cumsum(rng.normal(0, np.radians(noise["drift_yaw_deg_per_sqrt_s"]) * np.sqrt(dt), m))
    drift_t -= drift_t[0]
    drift_yaw -= drift_yaw[0]
    meas = np.empty_like(exact)
    for i in range(m):
        Rw = Rotation.from_rotvec(rng.normal(0, np.radians(noise["white_rotation_deg"]), 3))
        R = Rotation.from_rotvec([0, 0, drift_yaw[i]]).as_matrix() @ exact[i, :3, :3] @ Rw.as_matrix()
        t = exact[i, :3, 3] + drift_t[i] + rng.normal(0, noise["white_translation_m"], 3)
        meas[i] = make_pose(R, t)
    return times, meas, exact
