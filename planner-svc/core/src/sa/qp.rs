//! The primal group of SA's alternating minimisation: with the duals fixed, the problem in the states and
//! actions is a convex QP, solved by Clarabel.
//!
//! [`Subproblem`] is that problem as data (the nominal it is linearised about, the references, bounds,
//! corridor and the duals of every obstacle slot), so it can be dumped, solved again by another solver
//! (the cvxpy check in `tests/python`) and replayed. [`PrimalQp`] turns it into Clarabel's form
//! min 1/2 z'Pz + q'z s.t. Az + s = b, s in K, with z the deviation from the nominal: in world coordinates
//! (kilometres from the origin) the cost's constant would dwarf its optimum and eat the solver's precision. The problem's shape is fixed (every slot has its rows; an
//! unused one is inactive), so one solver is built once and only its data are updated each solve.
//!
//! Collisions are soft: each slot and step has a slack with a linear and a quadratic penalty, since a hard
//! half-space from a stale linearisation can make the QP infeasible; the safety check judges the result.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use serde::{Deserialize, Serialize};

use super::duals::{Duals, PlacedBox};
use crate::safety::BoxShape;
use crate::vehicle::{Action, State, ackermann_step, linearize};

/// The cost weights of SA's QP.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    /// On the distance from the reference position (1/m^2) and heading (1/rad^2): ||s - s*||^2.
    pub position: f64,
    pub heading: f64,
    /// On the deviation from the reference speed v* + gamma (s^2/m^2).
    pub speed: f64,
    /// On the wheel angle (1/rad^2).
    pub steer: f64,
    /// On the change of speed and wheel angle between steps.
    pub speed_rate: f64,
    pub steer_rate: f64,
    /// On the distance from the nominal (keeps the linearisation valid).
    pub proximal: f64,
    /// On each collision slack: linear (1/m) and quadratic (1/m^2).
    pub slack_linear: f64,
    pub slack_quadratic: f64,
    /// On each corridor slack: linear (1/m) and quadratic (1/m^2).
    pub edge_linear: f64,
    pub edge_quadratic: f64,
}

/// The corridor at one step: `lo <= normal . (p - origin) <= hi`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Corridor {
    pub normal: [f64; 2],
    pub origin: [f64; 2],
    pub lo: f64,
    pub hi: f64,
}

/// One obstacle slot at one step: lambda^T (D p - b) - mu^T h + slack >= margin, with (D, b) the obstacle's
/// box and (G, h) the ego's.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Collision {
    pub active: bool,
    pub obstacle: PlacedBox,
    pub duals: Duals,
    /// The distance to keep, m: d_safe plus the braking distance of the closing speed along the
    /// separating direction, at the nominal's speed.
    pub margin: f64,
    /// How the distance to keep grows with the ego's speed at this step, m per m/s (the margin is
    /// linearised about the nominal's speed); 0 in subproblems recorded before it existed.
    #[serde(default)]
    pub margin_slope: f64,
}

/// SA's primal subproblem with the duals fixed (paper eqs. 1, 2, dual), as data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Subproblem {
    pub dt: f64,
    pub wheelbase: f64,
    pub ego_half_length: f64,
    pub ego_half_width: f64,
    /// s_0 (x, y, theta) and the action applied before it (v, psi).
    pub start: [f64; 3],
    pub prev_action: [f64; 2],
    /// The nominal the dynamics are linearised about: H + 1 states (the first is `start`), H actions.
    pub nominal_states: Vec<[f64; 3]>,
    pub nominal_actions: Vec<[f64; 2]>,
    /// s* at each step (H + 1; the first is unused), v* + gamma for each action (H).
    pub reference_states: Vec<[f64; 3]>,
    pub reference_speeds: Vec<f64>,
    /// Eq. (2): action bounds, and per-step rate bounds (the speed's upper one is the engine's there).
    pub u_min: [f64; 2],
    pub u_max: [f64; 2],
    pub du_min: Vec<[f64; 2]>,
    pub du_max: Vec<[f64; 2]>,
    /// The track's corridor at steps 1..=H.
    pub corridor: Vec<Corridor>,
    /// Obstacle slots; `collisions[i * H + h - 1]` is slot i at step h.
    pub slots: usize,
    pub collisions: Vec<Collision>,
    pub weights: Weights,
}

impl Subproblem {
    /// A subproblem of `horizon` steps and `slots` obstacle slots, every value zero and every slot inactive.
    pub fn new(horizon: usize, slots: usize, weights: Weights) -> Self {
        Self {
            dt: 0.1,
            wheelbase: 2.87,
            ego_half_length: 2.345,
            ego_half_width: 0.925,
            start: [0.0; 3],
            prev_action: [0.0; 2],
            nominal_states: vec![[0.0; 3]; horizon + 1],
            nominal_actions: vec![[0.0; 2]; horizon],
            reference_states: vec![[0.0; 3]; horizon + 1],
            reference_speeds: vec![0.0; horizon],
            u_min: [0.0; 2],
            u_max: [0.0; 2],
            du_min: vec![[0.0; 2]; horizon],
            du_max: vec![[0.0; 2]; horizon],
            corridor: vec![Corridor::default(); horizon],
            slots,
            collisions: vec![Collision::default(); slots * horizon],
            weights,
        }
    }

    pub fn horizon(&self) -> usize {
        self.nominal_actions.len()
    }

    pub fn ego(&self) -> BoxShape {
        BoxShape { half_length: self.ego_half_length, half_width: self.ego_half_width }
    }

    /// A subproblem of a car driving straight along x at `v`, with every obstacle slot active beside it:
    /// typical data for the solver's one-time scaling.
    fn typical(horizon: usize, slots: usize, weights: Weights) -> Self {
        let mut sub = Self::new(horizon, slots, weights);
        let v = 30.0;
        for h in 0..=horizon {
            let x = v * sub.dt * h as f64;
            sub.nominal_states[h] = [x, 0.0, 0.0];
            sub.reference_states[h] = [x, 0.0, 0.0];
            sub.corridor[h.saturating_sub(1)] = Corridor { normal: [0.0, 1.0], origin: [x, 0.0], lo: -4.0, hi: 4.0 };
        }
        sub.nominal_actions.fill([v, 0.0]);
        sub.reference_speeds.fill(v);
        sub.prev_action = [v, 0.0];
        (sub.u_min, sub.u_max) = ([0.0, -0.6], [90.0, 0.6]);
        sub.du_min.fill([-1.2, -0.07]);
        sub.du_max.fill([0.4, 0.07]);
        for (k, c) in sub.collisions.iter_mut().enumerate() {
            let x = v * sub.dt * (k % horizon) as f64;
            let obstacle = PlacedBox { x, y: 3.0, yaw: 0.0, half_length: 2.345, half_width: 0.925 };
            let duals = Duals { lambda: [0.0, 0.0, 0.0, 1.0], mu: [0.0, 1.0, 0.0, 0.0], theta: 0.0 };
            *c = Collision { active: true, obstacle, duals, margin: 1.0, margin_slope: 0.0 };
        }
        sub
    }
}

/// Why a primal solve gave no usable solution.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolveError {
    #[error("the subproblem's size does not match the solver's")]
    Shape,
    #[error("the solver refused the data: {0}")]
    Data(String),
    #[error("the solver stopped with status {0:?}")]
    Status(SolverStatus),
}

/// Variable and row layout for horizon H and N slots. Variables: x_1..x_H (3 each), u_0..u_{H-1} (2 each),
/// one slack per slot and step (a step the car cannot help, such as the next one, then relaxes only
/// itself), one corridor slack per step. Rows: dynamics (zero cone), then the
/// nonnegative rows: action bounds, rate bounds, collisions, corridor (two per step), slacks >= 0.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Layout {
    h: usize,
    n: usize,
}

impl Layout {
    fn x(&self, h: usize, j: usize) -> usize {
        3 * (h - 1) + j
    }
    fn u(&self, h: usize, j: usize) -> usize {
        3 * self.h + 2 * h + j
    }
    fn slack(&self, i: usize, h: usize) -> usize {
        5 * self.h + i * self.h + h - 1
    }
    fn corridor_slack(&self, h: usize) -> usize {
        5 * self.h + self.n * self.h + h - 1
    }
    fn variables(&self) -> usize {
        (6 + self.n) * self.h
    }
    fn equalities(&self) -> usize {
        3 * self.h
    }
    fn rows(&self) -> usize {
        (14 + 2 * self.n) * self.h
    }
}

/// Triplets in a fixed order, and where each lands in compressed-column storage.
#[derive(Debug)]
struct Pattern {
    /// For each stored entry (column-major), the index of its triplet.
    from_triplet: Vec<usize>,
    matrix: CscMatrix<f64>,
}

impl Pattern {
    /// The pattern of `triplets`, every one kept (zeros included) so later values fit.
    fn new(rows: usize, cols: usize, triplets: &[(usize, usize, f64)]) -> Self {
        let mut order: Vec<usize> = (0..triplets.len()).collect();
        order.sort_by_key(|&k| (triplets[k].1, triplets[k].0));
        assert!(
            order.windows(2).all(|w| (triplets[w[0]].0, triplets[w[0]].1) != (triplets[w[1]].0, triplets[w[1]].1)),
            "each matrix entry is written once"
        );
        let mut colptr = vec![0; cols + 1];
        for &(_, c, _) in triplets {
            colptr[c + 1] += 1;
        }
        for c in 0..cols {
            colptr[c + 1] += colptr[c];
        }
        let rowval = order.iter().map(|&k| triplets[k].0).collect();
        let nzval = order.iter().map(|&k| triplets[k].2).collect();
        Self { from_triplet: order, matrix: CscMatrix::new(rows, cols, colptr, rowval, nzval) }
    }

    /// The stored values for `triplets` (same order as at construction).
    fn scatter(&self, triplets: &[(usize, usize, f64)], out: &mut [f64]) {
        for (slot, &k) in self.from_triplet.iter().enumerate() {
            out[slot] = triplets[k].2;
        }
    }
}

/// The solved primal step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PrimalSolution {
    /// The QP's optimal objective, constants included (the cost of the paper's C1 plus penalties).
    pub objective: f64,
    pub iterations: u32,
}

/// SA's primal QP with one Clarabel solver, reused across solves.
pub struct PrimalQp {
    layout: Layout,
    a: Pattern,
    triplets: Vec<(usize, usize, f64)>,
    a_values: Vec<f64>,
    q: Vec<f64>,
    b: Vec<f64>,
    /// The nominal of the last solve: the solution is a deviation from it.
    nominal_states: Vec<State>,
    nominal_actions: Vec<Action>,
    solver: DefaultSolver<f64>,
}

impl PrimalQp {
    /// A solver for subproblems of `horizon` steps and `slots` obstacle slots.
    pub fn new(horizon: usize, slots: usize, weights: Weights) -> Result<Self, SolveError> {
        let layout = Layout { h: horizon, n: slots };
        let typical = Subproblem::typical(horizon, slots, weights);
        let mut triplets = Vec::with_capacity(layout.rows() * 8);
        let mut b = vec![0.0; layout.rows()];
        constraints(&layout, &typical, &mut triplets, &mut b);
        let a = Pattern::new(layout.rows(), layout.variables(), &triplets);
        let mut q = vec![0.0; layout.variables()];
        linear_cost(&layout, &typical, &mut q);
        let p = quadratic_cost(&layout, &weights);
        let cones = [
            SupportedConeT::ZeroConeT(layout.equalities()),
            SupportedConeT::NonnegativeConeT(layout.rows() - layout.equalities()),
        ];
        // Presolve off, or data updates are refused. Iterative refinement off: it took about half of the
        // solve time and changed the objective by less than the tolerances (checked against cvxpy).
        // Tolerances of 1e-5: an interior-point iteration fewer than at 1e-6, still ten times inside the
        // cvxpy check's 1e-4.
        let settings = DefaultSettings {
            verbose: false,
            presolve_enable: false,
            iterative_refinement_enable: false,
            max_iter: 60,
            tol_gap_abs: 1e-5,
            tol_gap_rel: 1e-5,
            tol_feas: 1e-5,
            ..DefaultSettings::default()
        };
        let solver =
            DefaultSolver::new(&p, &q, &a.matrix, &b, &cones, settings).map_err(|e| SolveError::Data(e.to_string()))?;
        Ok(Self {
            a_values: vec![0.0; triplets.len()],
            nominal_states: vec![State::zeros(); horizon + 1],
            nominal_actions: vec![Action::zeros(); horizon],
            layout,
            a,
            triplets,
            q,
            b,
            solver,
        })
    }

    /// Solves `sub`; the solution's actions are read with [`PrimalQp::action`].
    pub fn solve(&mut self, sub: &Subproblem) -> Result<PrimalSolution, SolveError> {
        let layout = self.layout;
        if sub.horizon() != layout.h || sub.slots != layout.n || sub.collisions.len() != layout.n * layout.h {
            return Err(SolveError::Shape);
        }
        self.triplets.clear();
        constraints(&layout, sub, &mut self.triplets, &mut self.b);
        if self.triplets.len() != self.a_values.len() {
            return Err(SolveError::Shape);
        }
        self.a.scatter(&self.triplets, &mut self.a_values);
        let constant = linear_cost(&layout, sub, &mut self.q);
        for (kept, given) in self.nominal_states.iter_mut().zip(&sub.nominal_states) {
            *kept = State::from(*given);
        }
        for (kept, given) in self.nominal_actions.iter_mut().zip(&sub.nominal_actions) {
            *kept = Action::from(*given);
        }
        let data = |e: clarabel::solver::DataUpdateError| SolveError::Data(e.to_string());
        self.solver.update_A(&self.a_values).map_err(data)?;
        self.solver.update_b(&self.b).map_err(data)?;
        self.solver.update_q(&self.q).map_err(data)?;
        self.solver.solve();
        let solution = &self.solver.solution;
        match solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {
                Ok(PrimalSolution { objective: solution.obj_val + constant, iterations: solution.iterations })
            }
            status => Err(SolveError::Status(status)),
        }
    }

    /// State h (1..=H) of the last solution, as the linearised model predicts it.
    pub fn state(&self, h: usize) -> State {
        let x = &self.solver.solution.x;
        self.nominal_states[h] + State::new(x[self.layout.x(h, 0)], x[self.layout.x(h, 1)], x[self.layout.x(h, 2)])
    }

    /// How far the last solution moves a planned position from its nominal, at most, m.
    pub fn largest_move(&self) -> f64 {
        let x = &self.solver.solution.x;
        (1..=self.layout.h).map(|h| x[self.layout.x(h, 0)].hypot(x[self.layout.x(h, 1)])).fold(0.0, f64::max)
    }

    /// Action h of the last solution.
    pub fn action(&self, h: usize) -> Action {
        let x = &self.solver.solution.x;
        self.nominal_actions[h] + Action::new(x[self.layout.u(h, 0)], x[self.layout.u(h, 1)])
    }
}

impl std::fmt::Debug for PrimalQp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let l = &self.layout;
        f.debug_struct("PrimalQp").field("variables", &l.variables()).field("rows", &l.rows()).finish()
    }
}

/// Every constraint row of `sub` as triplets (in one fixed order, whatever the values) and the right-hand
/// side `b`, in the deviations from the nominal.
fn constraints(l: &Layout, sub: &Subproblem, t: &mut Vec<(usize, usize, f64)>, b: &mut [f64]) {
    let hz = l.h;
    let nominal = |h: usize| State::from(sub.nominal_states[h]);
    let action = |h: usize| Action::from(sub.nominal_actions[h]);
    // Dynamics: dx_h - A dx_{h-1} - B du_{h-1} = f(x_bar, u_bar) - x_bar_h (dx_0 = start - x_bar_0 is data).
    for h in 1..=hz {
        let lin = linearize(&nominal(h - 1), &action(h - 1), sub.wheelbase, sub.dt);
        let defect = ackermann_step(&nominal(h - 1), &action(h - 1), sub.wheelbase, sub.dt) - nominal(h);
        let known = if h == 1 { lin.a * (State::from(sub.start) - nominal(0)) } else { State::zeros() };
        for j in 0..3 {
            let row = 3 * (h - 1) + j;
            t.push((row, l.x(h, j), 1.0));
            if h > 1 {
                for k in 0..3 {
                    t.push((row, l.x(h - 1, k), -lin.a[(j, k)]));
                }
            }
            for k in 0..2 {
                t.push((row, l.u(h - 1, k), -lin.b[(j, k)]));
            }
            b[row] = defect[j] + known[j];
        }
    }
    // Action bounds and rate bounds, eq. (2).
    let (bounds, rates) = (3 * hz, 7 * hz);
    for h in 0..hz {
        let before = if h == 0 { Action::from(sub.prev_action) } else { action(h - 1) };
        let change = action(h) - before;
        for j in 0..2 {
            t.push((bounds + 4 * h + j, l.u(h, j), 1.0));
            b[bounds + 4 * h + j] = sub.u_max[j] - action(h)[j];
            t.push((bounds + 4 * h + 2 + j, l.u(h, j), -1.0));
            b[bounds + 4 * h + 2 + j] = action(h)[j] - sub.u_min[j];
            t.push((rates + 4 * h + j, l.u(h, j), 1.0));
            t.push((rates + 4 * h + 2 + j, l.u(h, j), -1.0));
            if h > 0 {
                t.push((rates + 4 * h + j, l.u(h - 1, j), -1.0));
                t.push((rates + 4 * h + 2 + j, l.u(h - 1, j), 1.0));
            }
            b[rates + 4 * h + j] = sub.du_max[h][j] - change[j];
            b[rates + 4 * h + 2 + j] = change[j] - sub.du_min[h][j];
        }
    }
    // Collisions: -n.dp_h + slope dv_{h-1} - slack <= n.p_bar_h - (margin + lambda^T b + mu^T h), with
    // n = D^T lambda: the margin grows by `margin_slope` per m/s of the speed that reaches step h.
    let ego = sub.ego();
    let collisions = 11 * hz;
    for i in 0..l.n {
        for h in 1..=hz {
            let row = collisions + i * hz + h - 1;
            let c = &sub.collisions[i * hz + h - 1];
            let p = nominal(h);
            let (n, slope, rhs) = if c.active {
                let n = c.duals.normal(&c.obstacle);
                let offset = c.duals.obstacle_offset(&c.obstacle) + c.duals.ego_offset(&ego);
                (n, c.margin_slope, n[0] * p[0] + n[1] * p[1] - (c.margin + offset))
            } else {
                ([0.0; 2], 0.0, 1.0)
            };
            t.push((row, l.x(h, 0), -n[0]));
            t.push((row, l.x(h, 1), -n[1]));
            t.push((row, l.u(h - 1, 0), slope));
            t.push((row, l.slack(i, h), -1.0));
            b[row] = rhs;
        }
    }
    // Corridor: lo - e <= normal . (p - origin) <= hi + e.
    let corridor = collisions + l.n * hz;
    for h in 1..=hz {
        let c = &sub.corridor[h - 1];
        let p = nominal(h);
        let lateral = c.normal[0] * (p[0] - c.origin[0]) + c.normal[1] * (p[1] - c.origin[1]);
        for (side, sign, bound) in [(0, 1.0, c.hi), (1, -1.0, -c.lo)] {
            let row = corridor + 2 * (h - 1) + side;
            t.push((row, l.x(h, 0), sign * c.normal[0]));
            t.push((row, l.x(h, 1), sign * c.normal[1]));
            t.push((row, l.corridor_slack(h), -1.0));
            b[row] = bound - sign * lateral;
        }
    }
    // Slacks >= 0.
    let slacks = corridor + 2 * hz;
    for k in 0..(l.n + 1) * hz {
        t.push((slacks + k, 5 * hz + k, -1.0));
        b[slacks + k] = 0.0;
    }
}

/// The quadratic part of the cost, upper triangular (it depends on the weights only).
fn quadratic_cost(l: &Layout, w: &Weights) -> CscMatrix<f64> {
    let mut entries = std::collections::BTreeMap::<(usize, usize), f64>::new();
    let mut add = |r: usize, c: usize, v: f64| *entries.entry((c.max(r), c.min(r))).or_insert(0.0) += v;
    for h in 1..=l.h {
        add(l.x(h, 0), l.x(h, 0), 2.0 * (w.position + w.proximal));
        add(l.x(h, 1), l.x(h, 1), 2.0 * (w.position + w.proximal));
        add(l.x(h, 2), l.x(h, 2), 2.0 * (w.heading + w.proximal));
    }
    for h in 0..l.h {
        add(l.u(h, 0), l.u(h, 0), 2.0 * (w.speed + w.proximal + w.speed_rate));
        add(l.u(h, 1), l.u(h, 1), 2.0 * (w.steer + w.proximal + w.steer_rate));
        if h > 0 {
            for (j, rate) in [(0, w.speed_rate), (1, w.steer_rate)] {
                add(l.u(h - 1, j), l.u(h - 1, j), 2.0 * rate);
                add(l.u(h - 1, j), l.u(h, j), -2.0 * rate);
            }
        }
    }
    for i in 0..l.n {
        for h in 1..=l.h {
            add(l.slack(i, h), l.slack(i, h), 2.0 * w.slack_quadratic);
        }
    }
    for h in 1..=l.h {
        add(l.corridor_slack(h), l.corridor_slack(h), 2.0 * w.edge_quadratic);
    }
    // Keyed (column, row) with row <= column: the upper triangle, in column-major order.
    let triplets: Vec<(usize, usize, f64)> = entries.into_iter().map(|((c, r), v)| (r, c, v)).collect();
    Pattern::new(l.variables(), l.variables(), &triplets).matrix
}

/// The linear part of the cost into `q`, in the deviations from the nominal; returns the constant, so that
/// 1/2 z'Pz + q'z + constant is the cost.
fn linear_cost(l: &Layout, sub: &Subproblem, q: &mut [f64]) -> f64 {
    let w = &sub.weights;
    let mut constant = 0.0;
    // weight (z + offset)^2 for a deviation z: 2 weight offset linear, weight offset^2 constant.
    let mut term = |k: usize, weight: f64, offset: f64, q: &mut [f64]| {
        q[k] += 2.0 * weight * offset;
        constant += weight * offset * offset;
    };
    q.fill(0.0);
    for h in 1..=l.h {
        let (r, nominal) = (sub.reference_states[h], sub.nominal_states[h]);
        for j in 0..3 {
            let weight = if j < 2 { w.position } else { w.heading };
            term(l.x(h, j), weight, nominal[j] - r[j], q);
        }
    }
    for h in 0..l.h {
        let u = sub.nominal_actions[h];
        let before = if h == 0 { sub.prev_action } else { sub.nominal_actions[h - 1] };
        term(l.u(h, 0), w.speed, u[0] - sub.reference_speeds[h], q);
        term(l.u(h, 1), w.steer, u[1], q);
        // The rate terms weight (du_h - du_{h-1} + change)^2: the linear part falls on both actions.
        for (j, rate) in [(0, w.speed_rate), (1, w.steer_rate)] {
            let change = u[j] - before[j];
            term(l.u(h, j), rate, change, q);
            if h > 0 {
                q[l.u(h - 1, j)] -= 2.0 * rate * change;
            }
        }
    }
    let corridor = l.corridor_slack(1);
    q[5 * l.h..corridor].iter_mut().for_each(|q| *q += w.slack_linear);
    q[corridor..].iter_mut().for_each(|q| *q += w.edge_linear);
    constant
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sa::SaConfig;

    #[test]
    fn on_a_free_straight_the_solution_is_the_nominal() {
        let w = SaConfig::default().weights;
        let mut sub = Subproblem::typical(20, 3, w);
        sub.collisions.iter_mut().for_each(|c| c.active = false);
        let mut qp = PrimalQp::new(20, 3, w).expect("solver builds");
        let solution = qp.solve(&sub).expect("solves");
        for h in 1..=20 {
            let (s, n) = (qp.state(h), sub.nominal_states[h]);
            assert!((s[0] - n[0]).abs() < 1e-3 && s[1].abs() < 1e-3 && s[2].abs() < 1e-4, "{h}: {s:?} vs {n:?}");
            assert!((qp.action(h - 1)[0] - 30.0).abs() < 1e-3);
        }
        assert!(solution.objective.abs() < 1e-4, "{solution:?}");
    }

    #[test]
    fn a_car_beside_pushes_the_solution_away_by_the_margin() {
        let w = SaConfig::default().weights;
        let mut sub = Subproblem::typical(20, 1, w);
        // The car beside at y = 3 with a margin of 1.5 m: the ego's centre must stay below
        // 3 - 0.925 - 0.925 - 1.5 = -0.35.
        sub.collisions.iter_mut().for_each(|c| c.margin = 1.5);
        let mut qp = PrimalQp::new(20, 1, w).expect("solver builds");
        qp.solve(&sub).expect("solves");
        // Once the steering rate lets it get there.
        let worst = (8..=20).map(|h| qp.state(h)[1]).fold(f64::NEG_INFINITY, f64::max);
        assert!(worst < -0.34 && worst > -0.4, "{worst}");
    }

    #[test]
    fn the_wrong_shape_is_an_error() {
        let w = SaConfig::default().weights;
        let mut qp = PrimalQp::new(20, 3, w).expect("solver builds");
        assert_eq!(qp.solve(&Subproblem::new(10, 3, w)), Err(SolveError::Shape));
    }
}
