#!/usr/bin/env python3
"""A task-space PD controller in plain Python, as the controller process of an anpid run:

    anpid run --controller-cmd "python3 examples/python/pd_controller.py"

tau = J(q)^T (Kp (x_d - x) + Kd (dx_d - dx)) + g(q), with x the end effector of the 2-link arm
of the run's [arm] section, g(q) its gravity torque, and x_d, dx_d the run's [reference]
(circle and line; other references hold the start point). Deterministic: the same states give
the same torques, so its log replays bit for bit (`anpid replay LOG --controller-cmd ...`).

Gains: --kp N/m (default 3000), --kd N s/m (default 150).

--predict: latency compensation from what the contract carries. Each state's `command_age_ns`
is the loop delay the plant measured (how old the newest command acting on the arm was); the
controller predicts the end effector forward by it, model-free, x^ = x + dx * age, and acts on
the error of x^ and of the reference at t + age. Over a link with delay this keeps the loop's
phase; at zero delay it is the plain PD.
"""

import argparse
import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "python"))

import anpid_contract as ac  # noqa: E402


def reference(spec):
    """x_d(t), dx_d(t) for the reference section of the configuration."""
    kind = spec.get("kind")
    if kind == "circle":
        cx, cy = spec["center"]
        r, f = spec["radius"], spec["frequency_hz"]
        w = 2 * math.pi * f

        def circle(t):
            return (cx + r * math.cos(w * t), cy + r * math.sin(w * t)), (
                -r * w * math.sin(w * t),
                r * w * math.cos(w * t),
            )

        return circle
    if kind == "line":
        (x0, y0), (x1, y1) = spec["from"], spec["to"]
        start, duration = spec["start_s"], spec["duration_s"]

        def line(t):
            s = min(max((t - start) / duration, 0.0), 1.0)
            blend = 3 * s * s - 2 * s * s * s
            rate = (6 * s - 6 * s * s) / duration if 0.0 < s < 1.0 else 0.0
            return (x0 + (x1 - x0) * blend, y0 + (y1 - y0) * blend), ((x1 - x0) * rate, (y1 - y0) * rate)

        return line
    print(f"pd_controller: reference kind {kind!r} not implemented: holding the start point", file=sys.stderr)
    return None


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kp", type=float, default=3000.0)
    parser.add_argument("--kd", type=float, default=150.0)
    parser.add_argument("--predict", action="store_true")
    options, _ = parser.parse_known_args()
    run = ac.RunInfo.from_argv_or_env()
    config = run.load_config()
    arm = config["arm"]
    l1, l2, m1, m2, g = arm["l1"], arm["l2"], arm["m1"], arm["m2"], arm["g"]
    kp, kd, predict = options.kp, options.kd, options.predict
    desired = reference(config.get("reference", {}))
    hold = []

    def step(state):
        q1, q2 = state.q
        dq1, dq2 = state.dq
        c1, s1 = math.cos(q1), math.sin(q1)
        c12, s12 = math.cos(q1 + q2), math.sin(q1 + q2)
        x = (l1 * c1 + l2 * c12, l1 * s1 + l2 * s12)
        j = ((-l1 * s1 - l2 * s12, -l2 * s12), (l1 * c1 + l2 * c12, l2 * c12))
        dx = (j[0][0] * dq1 + j[0][1] * dq2, j[1][0] * dq1 + j[1][1] * dq2)
        age = state.command_age_ns * 1e-9 if predict else 0.0
        if desired is None:
            if not hold:
                hold.append(x)
            xd, dxd = hold[0], (0.0, 0.0)
            xa, dxa = xd, dxd
        else:
            xd, dxd = desired(state.t)
            xa, dxa = desired(state.t + age) if age > 0.0 else (xd, dxd)
        # The error acted on: of the state predicted `age` ahead (the logged e stays the
        # measured one, which the tracking metrics take).
        xp = (x[0] + dx[0] * age, x[1] + dx[1] * age) if age > 0.0 else x
        fx = kp * (xa[0] - xp[0]) + kd * (dxa[0] - dx[0])
        fy = kp * (xa[1] - xp[1]) + kd * (dxa[1] - dx[1])
        gravity1 = (m1 + m2) * g * l1 * c1 + m2 * g * l2 * c12
        gravity2 = m2 * g * l2 * c12
        tau = (j[0][0] * fx + j[1][0] * fy + gravity1, j[0][1] * fx + j[1][1] * fy + gravity2)
        e = (xd[0] - x[0], xd[1] - x[1])
        de = (dxd[0] - dx[0], dxd[1] - dx[1])
        zero = (0.0, 0.0)
        # Every signal of the contract, in its order: tau, x, dx, x_d, dx_d, e, de, then zeros.
        return [tau, x, dx, xd, dxd, e, de] + [zero] * (ac.SIGNAL_COUNT - 7)

    return ac.connect(run).serve(step)


if __name__ == "__main__":
    sys.exit(main())
