#!/usr/bin/env python3
"""Independent reference for the firmware's depth Kalman filter (issue 5).

Generates seeded measurement sequences, runs a float64 numpy Kalman filter written from the
textbook equations (not from the Rust code), and writes `kalman_reference.csv` next to this
file: every input of every measurement and the expected state and covariance after it. The
Rust test `firmware/tests/kalman_reference.rs` replays the CSV through
`zfocus_firmware::DepthFusion` (f32) and asserts agreement to 1e-4 relative.

Differences from the firmware, on purpose, so the check is independent:
- float64 instead of f32;
- the covariance update is the textbook `P = (I - K H) P` (then symmetrised), not Joseph form;
- run 0 (paper 1's exact model, eqs. 10-11: A = [[1, 1], [0, 1]], measurement
  `[z_d, dz_g] = I x + noise`) is updated *jointly* with the 2x2 H = I and diagonal R,
  where the firmware fuses the two rows as sequential scalar updates;
- if filterpy is installed (`pip install filterpy`), the same runs are also pushed through
  `filterpy.kalman.KalmanFilter` and the largest difference is printed.

Run: `python3 firmware/tests/data/kalman_reference.py` (numpy only; deterministic).
"""

import csv
import math
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "kalman_reference.csv")


def f32(v):
    """Rounds to the nearest float32, as the firmware will read it."""
    return float(np.float32(v))


def fmt(v):
    """Shortest text that parses back to the same float (Rust parses it to the nearest f32)."""
    if isinstance(v, float) and math.isnan(v):
        return "NaN"
    return repr(float(v))


class Reference:
    """Kalman filter on x = [defocus nm, own rate nm/s] with white-acceleration noise."""

    def __init__(self, q, gate, rate_var0):
        self.q, self.gate, self.rate_var0 = q, gate, rate_var0
        self.x = None  # not started
        self.P = None
        self.t = None  # time of the state, us
        self.stage = None  # stage position at self.t, nm

    def predict(self, t_us, stage_nm):
        dt = (t_us - self.t) * 1e-6
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = self.q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        B = np.array([1.0, 0.0])
        self.x = F @ self.x + B * (stage_nm - self.stage)
        self.P = F @ self.P @ F.T + Q
        self.t, self.stage = t_us, stage_nm

    def start(self, t_us, z, r, stage_nm):
        self.x = np.array([z, 0.0])
        self.P = np.diag([r, self.rate_var0])
        self.t, self.stage = t_us, stage_nm

    def update(self, H, z, R, gate=True):
        """Vector update; returns (accepted, squared Mahalanobis distance)."""
        H, z, R = np.atleast_2d(H), np.atleast_1d(z), np.atleast_2d(R)
        y = z - H @ self.x
        S = H @ self.P @ H.T + R
        d2 = float(y @ np.linalg.solve(S, y))
        if gate and d2 > self.gate**2:
            return False, d2
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ y
        self.P = (np.eye(2) - K @ H) @ self.P
        self.P = 0.5 * (self.P + self.P.T)
        return True, d2


def run_paper(rng, rows):
    """Run 0: paper 1's model. 1 s frames (so the rate is nm per frame and H = I), the
    classifier's depth level z_d (sigma 200 nm) and the GPR increment dz_g (sigma 70 nm)."""
    q, gate, v0 = 1.0e4, 1.0e3, 1.0e6
    ref = Reference(q, gate, v0)
    n = 60
    truth = 3000.0 * np.sin(2 * np.pi * np.arange(n) / 25.0) + 40.0 * np.arange(n)
    r_d, r_g = 200.0**2, 70.0**2
    for k in range(n):
        t = k * 1_000_000
        z_d = f32(truth[k] + rng.normal(0, 200.0))
        if k == 0:
            ref.start(t, z_d, r_d, 0.0)
            rows.append(row(0, q, gate, v0, t, "A", "", z_d, r_d, 0.0, 0.0, "accepted", ref))
            continue
        dz_g = f32(truth[k] - truth[k - 1] + rng.normal(0, 70.0))
        ref.predict(t, 0.0)
        ok, _ = ref.update(np.eye(2), np.array([z_d, dz_g]), np.diag([r_d, r_g]), gate=False)
        assert ok
        # The absolute row of the pair has no expected state of its own: only the joint
        # result (after both rows) exists in this formulation.
        rows.append(row(0, q, gate, v0, t, "A", "", z_d, r_d, 0.0, 0.0, "accepted", None))
        rows.append(
            row(0, q, gate, v0, t, "I", t - 1_000_000, dz_g, r_g, 0.0, 0.0, "accepted", ref)
        )


def run_timed(rng, rows):
    """Run 1: irregular frame times (5-15 ms), a moving stage, absolute and increment
    measurements with their own variances, 20-sigma outliers, NaN and out-of-order frames."""
    q, gate, v0 = 1.0e5, 5.0, 4.0e8
    ref = Reference(q, gate, v0)
    t = 1_000_000
    prev_t = None
    obj = lambda ts: 1500.0 + 800.0 * ts + 600.0 * np.sin(2 * np.pi * 0.3 * ts)
    stage = lambda ts: f32(round(2000.0 * np.sin(2 * np.pi * 0.5 * ts)))  # whole nm, as the piezo
    outliers = {40, 41, 150, 300}
    nans = {77, 220}
    out_of_order = {120}
    for k in range(400):
        t += int(rng.integers(5_000, 15_001))
        ts = t * 1e-6
        s_t = stage(ts)
        defocus = obj(ts) + s_t
        if k in out_of_order:
            # A frame older than the last fused one: rejected, nothing changes.
            t_old = ref.t - 1_000
            rows.append(
                row(1, q, gate, v0, t_old, "A", "", f32(defocus), 2500.0, stage(t_old * 1e-6),
                    0.0, "invalid", ref)
            )
            continue
        r = f32(float(rng.uniform(1.0e3, 1.0e4)))
        increment = k > 0 and prev_t is not None and rng.uniform() < 0.3
        if k in nans:
            rows.append(row(1, q, gate, v0, t, "A", "", f32(defocus), float("nan"), s_t, 0.0,
                            "invalid", ref))
            continue
        if k == 0:
            z = f32(defocus + rng.normal(0, math.sqrt(r)))
            ref.start(t, z, r, s_t)
            rows.append(row(1, q, gate, v0, t, "A", "", z, r, s_t, 0.0, "accepted", ref))
        elif increment:
            s_from = stage(prev_t * 1e-6)
            true_dz = defocus - (obj(prev_t * 1e-6) + s_from)
            dz = f32(true_dz + rng.normal(0, math.sqrt(r)))
            if k in outliers:
                dz = f32(dz + 20.0 * math.sqrt(r + 1e6))
            ref.predict(t, s_t)
            span = (t - prev_t) * 1e-6
            ok, d2 = ref.update(np.array([[0.0, span]]), dz - (s_t - s_from), [[r]])
            check_margin(ok, d2, gate)
            rows.append(row(1, q, gate, v0, t, "I", prev_t, dz, r, s_t, s_from,
                            "accepted" if ok else "outlier", ref))
        else:
            z = f32(defocus + rng.normal(0, math.sqrt(r)))
            if k in outliers:
                z = f32(z + 20.0 * math.sqrt(r + ref.P[0, 0]))
            ref.predict(t, s_t)
            ok, d2 = ref.update(np.array([[1.0, 0.0]]), z, [[r]])
            check_margin(ok, d2, gate)
            rows.append(row(1, q, gate, v0, t, "A", "", z, r, s_t, 0.0,
                            "accepted" if ok else "outlier", ref))
        prev_t = t


def check_margin(ok, d2, gate):
    """Keeps every gate decision clear of the boundary, so f32 and f64 cannot disagree on it."""
    assert abs(math.sqrt(d2) - gate) > 0.05, f"distance {math.sqrt(d2)} too close to the gate"


def row(run, q, gate, v0, t, kind, from_us, value, var, stage, stage_from, outcome, ref):
    exp = ["", "", "", "", ""]
    if ref is not None:
        exp = [ref.x[0], ref.x[1], ref.P[0, 0], ref.P[0, 1], ref.P[1, 1]]
    return [run, fmt(q), fmt(gate), fmt(v0), t, kind, from_us, fmt(value), fmt(var), fmt(stage),
            fmt(stage_from), outcome] + [fmt(v) if v != "" else "" for v in exp]


def cross_check_with_filterpy(rows):
    """Replays the rows through filterpy (if installed); returns the largest relative gap."""
    try:
        from filterpy.kalman import KalmanFilter
    except ImportError:
        return None
    worst = 0.0
    kf, run, last_t, last_stage, pending = None, None, None, None, None
    for r in rows:
        q, v0, t, kind, from_us = float(r[1]), float(r[3]), int(r[4]), r[5], r[6]
        value, var, stage, stage_from, outcome = (float(r[7]), float(r[8]), float(r[9]),
                                                  float(r[10]), r[11])
        if int(r[0]) != run:
            run, kf = int(r[0]), KalmanFilter(dim_x=2, dim_z=1)
            kf.x = np.array([value, 0.0])
            kf.P = np.diag([var, v0])
            last_t, last_stage = t, stage
        elif outcome == "invalid":
            pass
        elif run == 0 and kind == "A":
            pending = value, var
            continue
        else:
            dt = (t - last_t) * 1e-6
            kf.predict(u=np.array([stage - last_stage]), B=np.array([[1.0], [0.0]]),
                       F=np.array([[1.0, dt], [0.0, 1.0]]), Q=q_matrix(q, dt))
            last_t, last_stage = t, stage
            if outcome == "outlier":
                pass  # the prediction stands
            elif run == 0:
                kf.dim_z = 2
                kf.update(np.array([pending[0], value]), R=np.diag([pending[1], var]),
                          H=np.eye(2))
            elif kind == "A":
                kf.update(np.array([value]), R=np.array([[var]]), H=np.array([[1.0, 0.0]]))
            else:
                span = (t - int(from_us)) * 1e-6
                kf.update(np.array([value - (stage - stage_from)]), R=np.array([[var]]),
                          H=np.array([[0.0, span]]))
        if r[12] != "":
            exp = np.array([float(v) for v in r[12:17]])
            x = np.ravel(kf.x)
            got = np.array([x[0], x[1], kf.P[0, 0], kf.P[0, 1], kf.P[1, 1]])
            scale = np.array([max(abs(exp[0]), math.sqrt(exp[2])),
                              max(abs(exp[1]), math.sqrt(exp[4])),
                              exp[2], math.sqrt(exp[2] * exp[4]), exp[4]])
            worst = max(worst, float(np.max(np.abs(got - exp) / scale)))
    return worst


def q_matrix(q, dt):
    return q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])


def main():
    rng = np.random.default_rng(20261214)
    rows = []
    run_paper(rng, rows)
    run_timed(rng, rows)
    header = ["run", "q_nm2_per_s3", "gate_sigma", "rate_var0_nm2_per_s2", "frame_time_us", "kind",
              "from_frame_time_us", "value_nm", "variance_nm2", "stage_nm", "stage_from_nm",
              "outcome", "defocus_nm", "rate_nm_per_s", "p00", "p01", "p11"]
    with open(OUT, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)
    counts = {o: sum(1 for r in rows if r[11] == o) for o in ("accepted", "outlier", "invalid")}
    print(f"wrote {len(rows)} rows to {OUT}: {counts}")
    gap = cross_check_with_filterpy(rows)
    if gap is None:
        print("filterpy not installed: cross-check skipped")
    else:
        print(f"filterpy cross-check: largest relative difference {gap:.3e}")


if __name__ == "__main__":
    main()
