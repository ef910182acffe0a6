"""An independent check of SA's primal step: rebuild each dumped subproblem from its data with cvxpy and
solve it, then compare the optimal objective with the one Clarabel reached from the Rust assembly.

Input: JSON lines of `lap_planner::sa::Recorded` (problem, objective). Output (stdout): one JSON object
with the number of problems, the largest relative objective difference, and each problem's figures. The
dynamics' linearisation, the boxes' half-spaces and the cost are written here from the paper's equations,
not from the Rust code's matrices, and the dumped duals are checked for feasibility.
"""

import json
import sys

import cvxpy as cp
import numpy as np


def linearise(s, u, L, dt):
    """The mid-step Ackermann model s' = f(s, u) and its Jacobians at (s, u): f(s) + A (s - s_bar) + B (u - u_bar)."""
    x, y, th = s
    v, psi = u
    turn = v * np.tan(psi) / L * dt
    mid = th + 0.5 * turn
    f = np.array([x + v * np.cos(mid) * dt, y + v * np.sin(mid) * dt, th + turn])
    dmid_dv = 0.5 * np.tan(psi) / L * dt
    dmid_dpsi = 0.5 * v / (L * np.cos(psi) ** 2) * dt
    A = np.array([[1, 0, -v * np.sin(mid) * dt], [0, 1, v * np.cos(mid) * dt], [0, 0, 1]])
    B = np.array(
        [
            [np.cos(mid) * dt - v * np.sin(mid) * dt * dmid_dv, -v * np.sin(mid) * dt * dmid_dpsi],
            [np.sin(mid) * dt + v * np.cos(mid) * dt * dmid_dv, v * np.cos(mid) * dt * dmid_dpsi],
            [np.tan(psi) / L * dt, v * dt / (L * np.cos(psi) ** 2)],
        ]
    )
    return f, A, B


def box_faces(b):
    """D o <= b for a box at (x, y, yaw) with half sizes: outward normals +e1, +e2, -e1, -e2."""
    c, s = np.cos(b["yaw"]), np.sin(b["yaw"])
    e1, e2 = np.array([c, s]), np.array([-s, c])
    D = np.array([e1, e2, -e1, -e2])
    half = np.array([b["half_length"], b["half_width"], b["half_length"], b["half_width"]])
    return D, D @ np.array([b["x"], b["y"]]) + half


def check_duals(lam, mu, D, theta, G):
    """lambda, mu >= 0, ||D^T lambda|| <= 1, mu^T G + lambda^T D R(theta) = 0."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s], [s, c]])
    residual = G.T @ mu + R.T @ D.T @ lam
    ok = (lam >= -1e-12).all() and (mu >= -1e-12).all() and np.linalg.norm(D.T @ lam) <= 1 + 1e-9
    return ok and np.abs(residual).max() < 1e-9


def solve(p):
    H, N = len(p["nominal_actions"]), p["slots"]
    w = p["weights"]
    L, dt = p["wheelbase"], p["dt"]
    X = cp.Variable((H + 1, 3))
    U = cp.Variable((H, 2))
    S = cp.Variable((N, H), nonneg=True)
    E = cp.Variable(H, nonneg=True)
    cons = [X[0] == np.array(p["start"])]
    for h in range(H):
        sb, ub = np.array(p["nominal_states"][h]), np.array(p["nominal_actions"][h])
        f, A, B = linearise(sb, ub, L, dt)
        cons.append(X[h + 1] == f + A @ (X[h] - sb) + B @ (U[h] - ub))
    prev = np.array(p["prev_action"])
    cons += [U >= np.array(p["u_min"]), U <= np.array(p["u_max"])]
    for h in range(H):
        before = prev if h == 0 else U[h - 1]
        cons += [U[h] - before >= np.array(p["du_min"][h]), U[h] - before <= np.array(p["du_max"][h])]
    G = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    hvec = np.array([p["ego_half_length"], p["ego_half_width"]] * 2)
    duals_ok = True
    for i in range(N):
        for h in range(1, H + 1):
            c = p["collisions"][i * H + h - 1]
            if not c["active"]:
                continue
            D, b = box_faces(c["obstacle"])
            lam, mu = np.array(c["duals"]["lambda"]), np.array(c["duals"]["mu"])
            duals_ok &= check_duals(lam, mu, D, c["duals"]["theta"], G)
            # The margin, linearised in the speed that reaches step h.
            margin = c["margin"] + c.get("margin_slope", 0.0) * (U[h - 1, 0] - p["nominal_actions"][h - 1][0])
            cons.append(lam @ (D @ X[h, :2] - b) - mu @ hvec + S[i, h - 1] >= margin)
    for h in range(1, H + 1):
        k = p["corridor"][h - 1]
        lateral = np.array(k["normal"]) @ (X[h, :2] - np.array(k["origin"]))
        cons += [lateral <= k["hi"] + E[h - 1], lateral >= k["lo"] - E[h - 1]]
    ref = np.array(p["reference_states"])
    nom_s, nom_u = np.array(p["nominal_states"]), np.array(p["nominal_actions"])
    cost = w["position"] * cp.sum_squares(X[1:, :2] - ref[1:, :2]) + w["heading"] * cp.sum_squares(X[1:, 2] - ref[1:, 2])
    cost += w["proximal"] * (cp.sum_squares(X[1:] - nom_s[1:]) + cp.sum_squares(U - nom_u))
    cost += w["speed"] * cp.sum_squares(U[:, 0] - np.array(p["reference_speeds"])) + w["steer"] * cp.sum_squares(U[:, 1])
    dU = cp.vstack([cp.reshape(U[0] - prev, (1, 2), order="C"), U[1:] - U[:-1]])
    cost += w["speed_rate"] * cp.sum_squares(dU[:, 0]) + w["steer_rate"] * cp.sum_squares(dU[:, 1])
    cost += w["slack_linear"] * cp.sum(S) + w["slack_quadratic"] * cp.sum_squares(S)
    cost += w["edge_linear"] * cp.sum(E) + w["edge_quadratic"] * cp.sum_squares(E)
    problem = cp.Problem(cp.Minimize(cost), cons)
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9)
    return problem.status, problem.value, bool(duals_ok), X.value, U.value


def main():
    rows = []
    for line in sys.stdin:
        if not line.strip():
            continue
        rec = json.loads(line)
        status, value, duals_ok, X, U = solve(rec["problem"])
        ours = rec["objective"]
        rel = abs(value - ours) / max(abs(value), 1.0) if ours is not None and value is not None else None
        rows.append({"status": status, "cvxpy": value, "clarabel": ours, "relative_difference": rel, "duals_feasible": duals_ok})
        if len(sys.argv) > 1 and sys.argv[1] == "--states":
            print(json.dumps({"X": X.tolist(), "U": U.tolist()}), file=sys.stderr)
    diffs = [r["relative_difference"] for r in rows if r["relative_difference"] is not None]
    print(json.dumps({"problems": len(rows), "max_relative_difference": max(diffs) if diffs else None, "rows": rows}))


if __name__ == "__main__":
    main()
