//! Vehicle parameters, the Ackermann kinematic bicycle used by the planners, and the mapping from
//! planned actions to the actuator command (throttle, steer, brake).
//!
//! The planners work with actions u = (v, psi): speed and front-wheel steering angle, as in the RDA
//! paper (Han et al. 2023, sec. III-B). The simulator and real vehicles take throttle/steer/brake.

use crate::math::interp_knots;

/// Physical parameters of a car: geometry, grip, powertrain. One struct feeds the offline reference,
/// the planners and the simulator, so they all agree on what the car can do.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleParams {
    /// Body length, m.
    pub length: f64,
    /// Body width, m.
    pub width: f64,
    /// Distance between the axles, m.
    pub wheelbase: f64,
    /// Largest front-wheel angle, rad (steer = 1 maps to this).
    pub max_steer: f64,
    /// Largest rate of the front-wheel angle, rad/s.
    pub max_steer_rate: f64,
    /// Mass, kg.
    pub mass: f64,
    /// Aerodynamic drag force per squared speed, N/(m/s)^2.
    pub drag_coeff: f64,
    /// Top speed, m/s.
    pub top_speed: f64,
    /// Lateral grip limit, m/s^2.
    pub grip_lat: f64,
    /// Longitudinal grip limit (braking, and traction when the engine could give more), m/s^2.
    pub grip_long: f64,
    /// Shape of the combined-grip limit: 1 is a diamond, 2 the friction ellipse.
    pub grip_exponent: f64,
    /// Engine-limited acceleration against speed: knots (speed m/s, acceleration m/s^2), sorted.
    pub drive_accel: Vec<(f64, f64)>,
}

impl VehicleParams {
    /// The MetaGrandPrix car of the paper's CARLA experiments: 4.69 m x 1.85 m, wheelbase 2.87 m, a
    /// sports car that tops out near 215 km/h on the Guia circuit's straights.
    pub fn metagrandprix() -> Self {
        Self {
            length: 4.69,
            width: 1.85,
            wheelbase: 2.87,
            max_steer: 0.61,
            max_steer_rate: 1.2,
            mass: 1845.0,
            drag_coeff: 0.42,
            top_speed: 61.0,
            grip_lat: 11.0,
            grip_long: 11.0,
            grip_exponent: 2.0,
            drive_accel: vec![(0.0, 7.0), (20.0, 7.0), (30.0, 5.0), (40.0, 3.6), (50.0, 2.6), (61.0, 1.8)],
        }
    }

    /// TUMFTM's racecar defaults (global_racetrajectory_optimization): 12 m/s^2 grip both ways,
    /// 70 m/s top speed, 1200 kg, drag 0.75 v^2 N, their drive-limited acceleration table, and their
    /// combined-grip exponent of 1 (`dyn_model_exp`: a diamond, more cautious than the ellipse).
    pub fn tumftm_racecar() -> Self {
        Self {
            length: 4.7,
            width: 2.0,
            wheelbase: 3.0,
            max_steer: 0.4,
            max_steer_rate: 1.5,
            mass: 1200.0,
            drag_coeff: 0.75,
            top_speed: 70.0,
            grip_lat: 12.0,
            grip_long: 12.0,
            grip_exponent: 1.0,
            drive_accel: vec![
                (0.0, 5.3),
                (36.0, 5.3),
                (40.0, 5.1),
                (44.0, 5.0),
                (48.0, 4.6),
                (52.0, 4.1),
                (56.0, 3.7),
                (60.0, 2.7),
                (66.0, 2.2),
                (72.0, 1.5),
            ],
        }
    }

    /// The same car with both grip limits scaled by `share` (in (0, 1]): what a planner plans with, so
    /// that tracking errors find tyre left to correct them.
    pub fn with_grip_share(&self, share: f64) -> Self {
        let share = if share.is_finite() { share.clamp(0.01, 1.0) } else { 1.0 };
        Self { grip_lat: self.grip_lat * share, grip_long: self.grip_long * share, ..self.clone() }
    }

    /// Engine-limited acceleration at speed `v`, m/s^2 (before drag and grip).
    pub fn drive_accel_at(&self, v: f64) -> f64 {
        interp_knots(&self.drive_accel, v)
    }

    /// Deceleration from aerodynamic drag at speed `v`, m/s^2 (positive).
    pub fn drag_decel_at(&self, v: f64) -> f64 {
        self.drag_coeff * v * v / self.mass
    }

    /// Longitudinal grip left when `a_lat` of the lateral grip is in use, m/s^2.
    pub fn long_grip_left(&self, a_lat: f64) -> f64 {
        let used = (a_lat.abs() / self.grip_lat).min(1.0);
        let e = self.grip_exponent;
        self.grip_long * (1.0 - used.powf(e)).max(0.0).powf(1.0 / e)
    }
}

/// Kinematic bicycle state s = (x, y, theta) and action u = (v, psi): speed and front-wheel angle.
pub type State = crate::math::Vector3<f64>;
/// Action u = (v, psi).
pub type Action = crate::math::Vector2<f64>;

/// s_{t+1} = A s_t + B u_t + c: the Ackermann model linearised about (s_bar, u_bar).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Linearization {
    pub a: crate::math::Matrix3<f64>,
    pub b: crate::math::Matrix3x2<f64>,
    pub c: crate::math::Vector3<f64>,
}

impl Linearization {
    /// The next state predicted by the linear model.
    pub fn predict(&self, s: &State, u: &Action) -> State {
        self.a * s + self.b * u + self.c
    }
}

/// One step of the nonlinear Ackermann model x' = v cos(theta), y' = v sin(theta), theta' = v tan(psi) / L,
/// integrated with the heading at the middle of the step. At 50 m/s a 0.1 s step covers 5 m, and the
/// forward-Euler chord would lie outside the arc by enough to make a tracking controller steer too much;
/// the midpoint chord is the arc's to second order.
pub fn ackermann_step(s: &State, u: &Action, wheelbase: f64, dt: f64) -> State {
    let (v, psi, theta) = (u[0], u[1], s[2]);
    let turn = v * psi.tan() / wheelbase * dt;
    let mid = theta + 0.5 * turn;
    State::new(s[0] + v * mid.cos() * dt, s[1] + v * mid.sin() * dt, theta + turn)
}

/// The linearisation of [`ackermann_step`] about (s_bar, u_bar): LAP's eq. (1) after the RDA paper (Han et
/// al. 2023, sec. III-B, eqs. 8-10). With th_m = th + v tan(psi) dt / (2L), the heading at mid-step:
///
/// ```text
/// A = [1 0 -v sin(th_m) dt; 0 1 v cos(th_m) dt; 0 0 1]
/// B = [cos(th_m) dt - v sin(th_m) dt m_v   -v sin(th_m) dt m_psi;
///      sin(th_m) dt + v cos(th_m) dt m_v    v cos(th_m) dt m_psi;
///      tan(psi) dt / L                      v dt / (L cos^2 psi)]
/// c = E(s_bar, u_bar) - A s_bar - B u_bar
/// ```
///
/// where m_v = tan(psi) dt / (2L) and m_psi = v dt / (2L cos^2 psi) are how the mid-step heading moves
/// with v and psi. With th_m = th and m_v = m_psi = 0 these are RDA's forward-Euler matrices exactly;
/// the two agree as dt -> 0. It is exact at its point: `predict(s_bar, u_bar) == ackermann_step(s_bar, u_bar)`.
pub fn linearize(s_bar: &State, u_bar: &Action, wheelbase: f64, dt: f64) -> Linearization {
    let (v, psi, th) = (u_bar[0], u_bar[1], s_bar[2]);
    let cos2 = psi.cos().powi(2);
    let mid = th + 0.5 * v * psi.tan() / wheelbase * dt;
    let (sin, cos) = mid.sin_cos();
    let (m_v, m_psi) = (psi.tan() * dt / (2.0 * wheelbase), v * dt / (2.0 * wheelbase * cos2));
    let a = crate::math::Matrix3::new(1.0, 0.0, -v * sin * dt, 0.0, 1.0, v * cos * dt, 0.0, 0.0, 1.0);
    let b = crate::math::Matrix3x2::new(
        cos * dt - v * sin * dt * m_v,
        -v * sin * dt * m_psi,
        sin * dt + v * cos * dt * m_v,
        v * cos * dt * m_psi,
        psi.tan() * dt / wheelbase,
        v * dt / (wheelbase * cos2),
    );
    let c = ackermann_step(s_bar, u_bar, wheelbase, dt) - a * s_bar - b * u_bar;
    Linearization { a, b, c }
}

/// The bounds of the paper's eq. (2): u_min <= u <= u_max and a_min <= u_{t+1} - u_t <= a_max
/// (the rate bounds are per planning step, so they carry the step length).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionBounds {
    pub u_min: Action,
    pub u_max: Action,
    pub du_min: Action,
    pub du_max: Action,
}

impl ActionBounds {
    /// Bounds for `car` with planning step `dt`: speed in [0, top speed], wheel angle within the
    /// steering lock; speed changes by at most the drive (up) and grip (down) limits, the wheel angle
    /// by the steering rate.
    pub fn for_vehicle(car: &VehicleParams, dt: f64) -> Self {
        Self {
            u_min: Action::new(0.0, -car.max_steer),
            u_max: Action::new(car.top_speed, car.max_steer),
            du_min: Action::new(-car.grip_long * dt, -car.max_steer_rate * dt),
            du_max: Action::new(car.drive_accel_at(0.0) * dt, car.max_steer_rate * dt),
        }
    }

    /// The action nearest to `u` that satisfies both bounds given the previous action `prev`.
    pub fn clamp(&self, prev: &Action, u: &Action) -> Action {
        let lo = (prev + self.du_min).sup(&self.u_min);
        let hi = (prev + self.du_max).inf(&self.u_max);
        u.sup(&lo).inf(&hi.sup(&lo))
    }

    /// Whether `u` satisfies both bounds after `prev`, with tolerance `eps`.
    pub fn admits(&self, prev: &Action, u: &Action, eps: f64) -> bool {
        let du = u - prev;
        (0..2).all(|i| {
            u[i] >= self.u_min[i] - eps
                && u[i] <= self.u_max[i] + eps
                && du[i] >= self.du_min[i] - eps
                && du[i] <= self.du_max[i] + eps
        })
    }
}

/// Longitudinal acceleration the actuators ask for, m/s^2: throttle scales the engine's limit, brake the
/// grip limit, and drag always acts. The simulator uses this; [`actuate`] is its inverse.
pub fn commanded_accel(car: &VehicleParams, speed: f64, throttle: f64, brake: f64) -> f64 {
    let v = speed.max(0.0);
    throttle.clamp(0.0, 1.0) * car.drive_accel_at(v) - brake.clamp(0.0, 1.0) * car.grip_long - car.drag_decel_at(v)
}

/// Actuator command for a wanted acceleration (m/s^2) and front-wheel angle (rad) at `speed`:
/// throttle and brake are never both on; steer is the wheel angle over the steering lock, in [-1, 1].
pub fn actuate(
    car: &VehicleParams,
    stamp_ns: u64,
    speed: f64,
    accel: f64,
    wheel_angle: f64,
) -> lap_proto::ControlCommand {
    let v = speed.max(0.0);
    let force_per_mass = accel + car.drag_decel_at(v);
    let (throttle, brake) = if force_per_mass >= 0.0 {
        ((force_per_mass / car.drive_accel_at(v).max(1e-6)).clamp(0.0, 1.0), 0.0)
    } else {
        (0.0, (-force_per_mass / car.grip_long).clamp(0.0, 1.0))
    };
    let steer = if wheel_angle.is_finite() { (wheel_angle / car.max_steer).clamp(-1.0, 1.0) } else { 0.0 };
    lap_proto::ControlCommand {
        stamp_ns,
        throttle: if throttle.is_finite() { throttle } else { 0.0 },
        steer,
        brake: if brake.is_finite() { brake } else { 1.0 },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linearisation_is_exact_at_its_point_and_first_order_near_it() {
        let car = VehicleParams::metagrandprix();
        let dt = 0.1;
        let s_bar = State::new(3.0, -2.0, 0.7);
        let u_bar = Action::new(20.0, 0.05);
        let lin = linearize(&s_bar, &u_bar, car.wheelbase, dt);
        let exact = ackermann_step(&s_bar, &u_bar, car.wheelbase, dt);
        assert!((lin.predict(&s_bar, &u_bar) - exact).norm() < 1e-12);
        // The error of the linear model shrinks quadratically with the perturbation.
        let err = |eps: f64| {
            let s = s_bar + State::new(eps, -eps, eps * 0.1);
            let u = u_bar + Action::new(eps * 10.0, eps * 0.01);
            (lin.predict(&s, &u) - ackermann_step(&s, &u, car.wheelbase, dt)).norm()
        };
        let (e1, e2) = (err(0.1), err(0.05));
        assert!(e1 > 0.0 && e2 < e1 / 3.0, "errors {e1} {e2}");
        // A and B are the Jacobians: central differences agree.
        let h = 1e-6;
        for i in 0..3 {
            let mut d = State::zeros();
            d[i] = h;
            let col = (ackermann_step(&(s_bar + d), &u_bar, car.wheelbase, dt)
                - ackermann_step(&(s_bar - d), &u_bar, car.wheelbase, dt))
                / (2.0 * h);
            assert!((col - lin.a.column(i)).norm() < 1e-6, "A column {i}");
        }
        for i in 0..2 {
            let mut d = Action::zeros();
            d[i] = h;
            let col = (ackermann_step(&s_bar, &(u_bar + d), car.wheelbase, dt)
                - ackermann_step(&s_bar, &(u_bar - d), car.wheelbase, dt))
                / (2.0 * h);
            assert!((col - lin.b.column(i)).norm() < 1e-6, "B column {i}");
        }
    }

    #[test]
    fn with_no_turn_the_step_is_the_rda_euler_step() {
        let car = VehicleParams::metagrandprix();
        let (s, u, dt) = (State::new(1.0, 2.0, 0.4), Action::new(15.0, 0.0), 0.1);
        let lin = linearize(&s, &u, car.wheelbase, dt);
        let rda_a = crate::math::Matrix3::new(
            1.0,
            0.0,
            -15.0 * 0.4f64.sin() * dt,
            0.0,
            1.0,
            15.0 * 0.4f64.cos() * dt,
            0.0,
            0.0,
            1.0,
        );
        assert!((lin.a - rda_a).norm() < 1e-12);
        assert!((lin.b[(2, 1)] - 15.0 * dt / car.wheelbase).abs() < 1e-12);
    }

    #[test]
    fn bounds_clamp_respects_values_and_rates() {
        let car = VehicleParams::metagrandprix();
        let b = ActionBounds::for_vehicle(&car, 0.1);
        let prev = Action::new(10.0, 0.0);
        let u = b.clamp(&prev, &Action::new(100.0, 1.0));
        assert!(b.admits(&prev, &u, 1e-12));
        assert!((u[0] - (10.0 + car.drive_accel_at(0.0) * 0.1)).abs() < 1e-12);
        assert!((u[1] - car.max_steer_rate * 0.1).abs() < 1e-12);
        let u = b.clamp(&Action::new(0.1, -car.max_steer), &Action::new(-5.0, -2.0));
        assert_eq!(u, Action::new(0.0, -car.max_steer));
        assert!(!b.admits(&prev, &Action::new(100.0, 0.0), 1e-9));
    }

    #[test]
    fn actuate_inverts_commanded_accel() {
        let car = VehicleParams::metagrandprix();
        for &(v, a) in &[(0.0, 3.0), (30.0, 1.0), (30.0, -4.0), (55.0, -0.2), (10.0, 0.0)] {
            let cmd = actuate(&car, 0, v, a, 0.1);
            assert!(cmd.throttle == 0.0 || cmd.brake == 0.0);
            let back = commanded_accel(&car, v, cmd.throttle, cmd.brake);
            assert!((back - a).abs() < 1e-9, "v {v} a {a} -> {back}");
        }
        // Beyond the limits the command saturates instead of overflowing its range.
        let cmd = actuate(&car, 0, 20.0, 50.0, 9.0);
        assert_eq!((cmd.throttle, cmd.brake, cmd.steer), (1.0, 0.0, 1.0));
        let cmd = actuate(&car, 0, 20.0, f64::NAN, f64::NAN);
        assert!(cmd.throttle.is_finite() && cmd.brake.is_finite() && cmd.steer == 0.0);
    }

    #[test]
    fn grip_left_follows_the_ellipse() {
        let car = VehicleParams::metagrandprix();
        assert_eq!(car.long_grip_left(0.0), car.grip_long);
        assert_eq!(car.long_grip_left(car.grip_lat * 2.0), 0.0);
        let half = car.long_grip_left(car.grip_lat * 0.6);
        assert!((half - car.grip_long * 0.8).abs() < 1e-9);
    }
}
