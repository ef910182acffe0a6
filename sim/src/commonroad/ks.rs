//! CommonRoad's kinematic single-track model (KS) with the BMW 320i's parameters (vehicle type 2), as
//! the solution checker integrates it: the state at the rear axle (x, y, steering angle, speed, yaw),
//! inputs (steering rate, acceleration) constant over a time step, the model's own input constraints
//! applied inside the dynamics, and a friction circle on the inputs.
//!
//! The ego of a CommonRoad run is this model, driven by the planner's commands, so every state the
//! solution lists follows from the one before it exactly as the checker will recompute it.

use lap_planner::vehicle::VehicleParams;

/// Parameters of CommonRoad vehicle type 2 (BMW 320i), from `commonroad-vehicle-models`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KsParams {
    /// Body length and width, m.
    pub length: f64,
    pub width: f64,
    /// Centre of gravity to the front and to the rear axle, m.
    pub a: f64,
    pub b: f64,
    /// Steering angle bounds, rad, and steering rate bound, rad/s.
    pub max_steer: f64,
    pub max_steer_rate: f64,
    /// Largest acceleration either way, m/s^2 (also the friction circle's radius).
    pub a_max: f64,
    /// Above this speed the engine's acceleration falls as a_max * v_switch / v, m/s.
    pub v_switch: f64,
    pub v_min: f64,
    pub v_max: f64,
}

/// CommonRoad's vehicle type id of [`BMW_320I`].
pub const VEHICLE_TYPE: u32 = 2;

pub const BMW_320I: KsParams = KsParams {
    length: 4.508,
    width: 1.61,
    a: 1.1561957064,
    b: 1.4227170936,
    max_steer: 1.066,
    max_steer_rate: 0.4,
    a_max: 11.5,
    v_switch: 7.319,
    v_min: -13.9,
    v_max: 50.8,
};

/// Share of the friction circle the ego's inputs may use (rounding stays clear of the limit).
const FRICTION_SHARE: f64 = 0.98;

/// Integration substeps per time step (RK4): far below the checker's 2 cm tolerance.
const SUBSTEPS: usize = 20;

/// A state as a solution lists it: the position is the body's centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KsState {
    pub time_step: u64,
    pub x: f64,
    pub y: f64,
    pub steering_angle: f64,
    pub velocity: f64,
    pub orientation: f64,
}

impl KsParams {
    /// Front to rear axle, m.
    pub fn wheelbase(&self) -> f64 {
        self.a + self.b
    }

    /// The car as the planner sees it: this body, steering and acceleration; full grip is the friction
    /// circle, and the engine's limit falls with speed as the model's does.
    pub fn vehicle(&self) -> VehicleParams {
        let drive = [0.0, self.v_switch, 10.0, 15.0, 20.0, 30.0, 40.0, self.v_max];
        VehicleParams {
            length: self.length,
            width: self.width,
            wheelbase: self.wheelbase(),
            max_steer: self.max_steer,
            max_steer_rate: self.max_steer_rate,
            mass: 1093.3,
            drag_coeff: 0.0,
            top_speed: self.v_max,
            grip_lat: self.a_max,
            grip_long: self.a_max,
            grip_exponent: 2.0,
            drive_accel: drive.iter().map(|&v| (v, self.engine_limit(v))).collect(),
        }
    }

    /// The largest forward acceleration at speed `v`, m/s^2.
    fn engine_limit(&self, v: f64) -> f64 {
        if v > self.v_switch { self.a_max * self.v_switch / v } else { self.a_max }
    }

    /// The model's own constraints on the inputs at a state (vehiclemodels' `steering_constraints` and
    /// `acceleration_constraints`).
    fn constrain(&self, steer: f64, v: f64, u: [f64; 2]) -> [f64; 2] {
        let rate = if (steer <= -self.max_steer && u[0] <= 0.0) || (steer >= self.max_steer && u[0] >= 0.0) {
            0.0
        } else {
            u[0].clamp(-self.max_steer_rate, self.max_steer_rate)
        };
        let accel = if (v <= self.v_min && u[1] <= 0.0) || (v >= self.v_max && u[1] >= 0.0) {
            0.0
        } else {
            u[1].clamp(-self.a_max, self.engine_limit(v))
        };
        [rate, accel]
    }

    /// The rear-axle state's derivative under inputs `u`.
    fn derivative(&self, x: &[f64; 5], u: [f64; 2]) -> [f64; 5] {
        let u = self.constrain(x[2], x[3], u);
        [x[3] * x[4].cos(), x[3] * x[4].sin(), u[0], u[1], x[3] / self.wheelbase() * x[2].tan()]
    }

    /// The inputs that steer towards `steer` and reach `speed` in `dt`, within the input bounds and the
    /// friction circle at `state`.
    pub fn inputs_towards(&self, state: &KsState, steer: f64, speed: f64, dt: f64) -> [f64; 2] {
        let circle = FRICTION_SHARE * self.a_max;
        let lateral = state.velocity * state.velocity / self.wheelbase() * state.steering_angle.tan();
        let room = (circle * circle - lateral * lateral).max(0.0).sqrt();
        let accel = ((speed - state.velocity) / dt).clamp(-room, room.min(self.engine_limit(state.velocity)));
        // The checker judges each step's inputs against the friction circle at the state the step starts
        // from, so the wheel angle the step ends at must keep the lateral acceleration inside it at the
        // speed it ends at.
        let v_next = (state.velocity + accel * dt).abs().max(1e-3);
        let grip_steer = (circle * self.wheelbase() / (v_next * v_next)).atan();
        let steer = steer.clamp(-self.max_steer, self.max_steer).clamp(-grip_steer, grip_steer);
        let rate = ((steer - state.steering_angle) / dt).clamp(-self.max_steer_rate, self.max_steer_rate);
        [rate, accel]
    }

    /// The state one time step `dt` later under inputs `u` held constant.
    pub fn step(&self, state: &KsState, u: [f64; 2], dt: f64) -> KsState {
        let (sin, cos) = state.orientation.sin_cos();
        let mut x =
            [state.x - self.b * cos, state.y - self.b * sin, state.steering_angle, state.velocity, state.orientation];
        let h = dt / SUBSTEPS as f64;
        let add = |x: &[f64; 5], k: &[f64; 5], f: f64| std::array::from_fn::<f64, 5, _>(|i| x[i] + f * k[i]);
        for _ in 0..SUBSTEPS {
            let k1 = self.derivative(&x, u);
            let k2 = self.derivative(&add(&x, &k1, 0.5 * h), u);
            let k3 = self.derivative(&add(&x, &k2, 0.5 * h), u);
            let k4 = self.derivative(&add(&x, &k3, h), u);
            x = std::array::from_fn(|i| x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
        }
        let (sin, cos) = x[4].sin_cos();
        KsState {
            time_step: state.time_step + 1,
            x: x[0] + self.b * cos,
            y: x[1] + self.b * sin,
            steering_angle: x[2],
            velocity: x[3],
            orientation: x[4],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at_speed(v: f64) -> KsState {
        KsState { time_step: 0, x: 0.0, y: 0.0, steering_angle: 0.0, velocity: v, orientation: 0.0 }
    }

    #[test]
    fn a_constant_turn_follows_the_circle_of_the_rear_axle() {
        let p = BMW_320I;
        let steer = 0.1;
        let mut s = KsState { steering_angle: steer, ..at_speed(10.0) };
        for _ in 0..10 {
            s = p.step(&s, [0.0, 0.0], 0.1);
        }
        // One second at 10 m/s on a circle of radius L / tan(steer) about the rear axle.
        let r = p.wheelbase() / steer.tan();
        let yaw = 10.0 / r;
        assert!((s.orientation - yaw).abs() < 1e-9, "{s:?}");
        let rear = [s.x - p.b * yaw.cos(), s.y - p.b * yaw.sin()];
        let expected = [-p.b + r * yaw.sin(), r * (1.0 - yaw.cos())];
        assert!((rear[0] - expected[0]).abs() < 1e-7 && (rear[1] - expected[1]).abs() < 1e-7, "{rear:?}");
    }

    #[test]
    fn inputs_keep_the_bounds_and_the_friction_circle() {
        let p = BMW_320I;
        let u = p.inputs_towards(&at_speed(20.0), 0.5, 40.0, 0.1);
        assert_eq!(u[0], p.max_steer_rate);
        assert!((u[1] - p.a_max * p.v_switch / 20.0).abs() < 1e-12, "the engine's limit at 20 m/s: {u:?}");
        // Braking hard in a 7.8 m/s^2 turn: what the friction circle leaves, no more.
        let cornering = KsState { steering_angle: 0.05, ..at_speed(20.0) };
        let u = p.inputs_towards(&cornering, 0.05, 0.0, 0.1);
        let lateral = 400.0 / p.wheelbase() * 0.05f64.tan();
        assert!(u[1] < -7.0 && u[1].hypot(lateral) <= p.a_max, "{u:?}");
        // No wheel angle beyond what the circle allows at the step's end: a swerve asking 0.1 rad at
        // 21.6 m/s (16 m/s^2 sideways) gets the 11.3 m/s^2 the checker accepts.
        let fast = KsState { steering_angle: 0.05, ..at_speed(21.6) };
        let next = p.step(&fast, p.inputs_towards(&fast, 0.1, 21.6, 0.1), 0.1);
        let lateral = next.velocity.powi(2) / p.wheelbase() * next.steering_angle.tan();
        assert!(next.steering_angle > 0.06 && lateral <= FRICTION_SHARE * p.a_max + 1e-9, "{next:?}: {lateral}");
        // The model's own constraint: no steering past the lock.
        let locked = KsState { steering_angle: p.max_steer, ..at_speed(5.0) };
        assert_eq!(p.step(&locked, [0.4, 0.0], 0.1).steering_angle, p.max_steer);
    }
}
