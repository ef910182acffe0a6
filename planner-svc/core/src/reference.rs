//! The offline reference: the friction-limited speed envelope along a track's line.
//!
//! The planners drive along the track's line and need, before the race, the fastest speed the car
//! could carry at every point: the speed they track on a clear road and the bound they may never
//! exceed. This is the classic forward-backward ("ggv") profile, the same idea as TUMFTM's
//! `global_racetrajectory_optimization` velocity profile:
//!
//! 1. Cornering limit: `v_max(s) = min(top_speed, sqrt(grip_lat / |curvature(s)|))`.
//! 2. Forward pass (acceleration): from each point to the next, the car gains what the engine gives,
//!    capped by the longitudinal grip the corner leaves (`long_grip_left(v^2 curvature)`), minus drag:
//!    `a = min(drive_accel_at(v), long_grip_left(v^2 k)) - drag_decel_at(v)`.
//! 3. Backward pass (braking), run on the result of the forward pass from the end backwards: the car
//!    can shed `long_grip_left(v^2 k) + drag_decel_at(v)` (drag helps braking).
//!
//! Each step uses the exact kinematics of constant acceleration over the step, `v' = sqrt(v^2 + 2 a
//! ds)`, with the acceleration re-evaluated at the step's mid speed and mid curvature (a predictor-
//! corrector), because the acceleration falls steeply with speed (drive table, drag) and with lateral
//! load. The track is a loop, so each pass starts at the slowest point of its input and sweeps laps
//! until nothing changes (at least two): the speed arriving at the start/finish line then agrees with
//! the speed leaving it.
//!
//! A car cornering exactly at `v_max` has no longitudinal grip left to fight drag, so on a steady
//! corner the envelope settles a hair below `sqrt(grip_lat R)` (0.01 % for the default car on a
//! 100 m radius), where the grip left balances the drag: that is physics, not an error.
//!
//! [`speed_envelope_scaled`] scales both grip limits, so planners can keep a safety margin from the
//! tyres' limit without changing the engine or the top speed.

use crate::track::Track;
use crate::vehicle::VehicleParams;

/// Smallest grip scale [`speed_envelope_scaled`] accepts; smaller, non-finite or non-positive
/// values are raised to it.
pub const MIN_GRIP_SCALE: f64 = 0.01;

/// Most laps a pass sweeps before giving up on convergence (it converges in two or three).
const MAX_LAPS: usize = 20;

/// A pass has converged when no speed changed by more than this over a lap, m/s.
const CONVERGED: f64 = 1e-9;

/// Tolerance of the implicit step, m/s.
const STEP_TOL: f64 = 1e-10;

/// Speeds at the points of a track, m/s, on its uniform grid (point k at s = k * ds, closed loop).
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedEnvelope {
    speeds: Vec<f64>,
    ds: f64,
}

impl SpeedEnvelope {
    /// An envelope from speeds (m/s) at spacing `ds` (m), point k at s = k * ds, closed; `None`
    /// unless there is at least one speed, every speed is finite and non-negative, and ds is finite
    /// and positive. For planners that compute their own reference on a track's grid.
    pub fn from_speeds(speeds: Vec<f64>, ds: f64) -> Option<SpeedEnvelope> {
        let valid =
            !speeds.is_empty() && ds.is_finite() && ds > 0.0 && speeds.iter().all(|v| v.is_finite() && *v >= 0.0);
        valid.then_some(SpeedEnvelope { speeds, ds })
    }

    /// The speed at arc length `s` (wrapped onto the loop), m/s, linearly interpolated.
    pub fn speed_at(&self, s: f64) -> f64 {
        let n = self.speeds.len();
        let length = self.length();
        let f = s.rem_euclid(length) / self.ds;
        // `as` saturates (NaN -> 0) and the `min` keeps the rounding at the very end in range.
        let i = (f.floor() as usize).min(n - 1);
        let t = (f - i as f64).clamp(0.0, 1.0);
        let j = if i + 1 == n { 0 } else { i + 1 };
        self.speeds[i] + t * (self.speeds[j] - self.speeds[i])
    }

    /// The speeds at the track's points, m/s.
    pub fn speeds(&self) -> &[f64] {
        &self.speeds
    }

    /// Spacing of the points, m.
    pub fn ds(&self) -> f64 {
        self.ds
    }

    /// Length of the loop, m.
    pub fn length(&self) -> f64 {
        self.ds * self.speeds.len() as f64
    }

    /// Time for one lap at the envelope, s: the integral of ds / v around the loop, trapezoidal in
    /// 1 / v. Infinite if the envelope stops anywhere.
    pub fn lap_time(&self) -> f64 {
        let n = self.speeds.len();
        let inv = |v: f64| if v > 0.0 { 1.0 / v } else { f64::INFINITY };
        (0..n).map(|i| 0.5 * self.ds * (inv(self.speeds[i]) + inv(self.speeds[(i + 1) % n]))).sum()
    }

    /// The highest speed of the envelope, m/s.
    pub fn max_speed(&self) -> f64 {
        self.speeds.iter().copied().fold(0.0, f64::max)
    }
}

/// The friction-limited speed envelope of `car` along `track`'s line (full grip).
pub fn speed_envelope(track: &Track, car: &VehicleParams) -> SpeedEnvelope {
    speed_envelope_scaled(track, car, 1.0)
}

/// The speed envelope with both grip limits (`grip_lat`, `grip_long`) multiplied by `grip_scale`,
/// in (0, 1]: 0.9 keeps a 10 % margin from the tyres' limit. Values above 1 are lowered to 1, and
/// values below [`MIN_GRIP_SCALE`] (or NaN) raised to it, so a bad scale never adds speed.
pub fn speed_envelope_scaled(track: &Track, car: &VehicleParams, grip_scale: f64) -> SpeedEnvelope {
    let scale = if grip_scale.is_nan() { MIN_GRIP_SCALE } else { grip_scale.clamp(MIN_GRIP_SCALE, 1.0) };
    let mut car = car.clone();
    car.grip_lat *= scale;
    car.grip_long *= scale;
    let kappa: Vec<f64> = track.points().iter().map(|p| p.curvature.abs()).collect();
    let ds = track.ds();
    let top = if car.top_speed.is_finite() { car.top_speed.max(0.0) } else { 0.0 };
    let limit: Vec<f64> = kappa
        .iter()
        .map(|&k| {
            let corner = (car.grip_lat.max(0.0) / k).sqrt();
            // k == 0 gives +inf (no corner limit); NaN parameters give NaN, which min() discards.
            top.min(corner)
        })
        .collect();
    let accel = |v: f64, k: f64| car.drive_accel_at(v).min(car.long_grip_left(v * v * k)) - car.drag_decel_at(v);
    let brake = |v: f64, k: f64| car.long_grip_left(v * v * k) + car.drag_decel_at(v);
    let forward = sweep(&limit, &kappa, ds, Direction::Forward, accel);
    let speeds = sweep(&forward, &kappa, ds, Direction::Backward, brake);
    SpeedEnvelope { speeds, ds }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Direction {
    Forward,
    Backward,
}

/// One closed-loop pass: starting at the slowest point of `cap`, each next point (in `dir`) gets
/// min(cap, speed reachable from the previous one under acceleration `gain(v, k)` m/s^2), sweeping
/// laps until no speed changes.
fn sweep(cap: &[f64], kappa: &[f64], ds: f64, dir: Direction, gain: impl Fn(f64, f64) -> f64) -> Vec<f64> {
    let n = cap.len();
    let mut out = cap.to_vec();
    if n == 0 {
        return out;
    }
    let start = (0..n).min_by(|&a, &b| cap[a].total_cmp(&cap[b])).unwrap_or(0);
    let step_index = |i: usize| match dir {
        Direction::Forward => (i + 1) % n,
        Direction::Backward => (i + n - 1) % n,
    };
    let mut v = out[start];
    for lap in 0..MAX_LAPS {
        let mut i = start;
        let mut change: f64 = 0.0;
        for _ in 0..n {
            let j = step_index(i);
            let reach = step(v, kappa[i], kappa[j], ds, &gain);
            let next = cap[j].min(reach);
            change = change.max((out[j] - next).abs());
            out[j] = next;
            v = next;
            i = j;
        }
        if lap >= 1 && change <= CONVERGED {
            break;
        }
    }
    out
}

/// Speed after `ds` metres from speed `v` with curvature going from `k0` to `k1`, under constant
/// acceleration over the step evaluated at the step's mid speed and mid curvature: the fixed point
/// w = sqrt(v^2 + 2 ds gain((v + w) / 2, (k0 + k1) / 2)).
///
/// A few fixed-point iterations from the start-state predictor usually settle it to [`STEP_TOL`];
/// near the cornering limit the grip left falls so steeply with speed that they oscillate, and the
/// root is then bisected on [0, g(0)] (for a gain that does not grow with speed, w - g(w) is
/// increasing there, so the root is unique and bracketed).
fn step(v: f64, k0: f64, k1: f64, ds: f64, gain: &impl Fn(f64, f64) -> f64) -> f64 {
    let km = 0.5 * (k0 + k1);
    let g = |w: f64| (v * v + 2.0 * gain(0.5 * (v + w), km) * ds).max(0.0).sqrt();
    let mut w = (v * v + 2.0 * gain(v, k0) * ds).max(0.0).sqrt();
    for _ in 0..4 {
        let next = g(w);
        if (next - w).abs() <= STEP_TOL {
            return next;
        }
        w = next;
    }
    let (mut lo, mut hi) = (0.0, g(0.0));
    for _ in 0..64 {
        if hi - lo <= STEP_TOL {
            break;
        }
        let mid = 0.5 * (lo + hi);
        if mid > g(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use std::f64::consts::TAU;

    use super::*;

    fn circle(r: f64) -> Track {
        let mut text = String::new();
        for k in 0..200 {
            let a = TAU * k as f64 / 200.0;
            text.push_str(&format!("{},{}\n", r * a.cos(), r * a.sin()));
        }
        Track::from_raceline_csv("circle", &text, 10.0).expect("circle")
    }

    fn shared(rel: &str) -> String {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/tracks/");
        std::fs::read_to_string(format!("{path}{rel}")).expect("shared track data is readable")
    }

    #[test]
    fn a_circle_is_driven_at_the_cornering_limit() {
        let car = VehicleParams::metagrandprix();
        let env = speed_envelope(&circle(100.0), &car);
        let v = (car.grip_lat * 100.0).sqrt();
        for &s in env.speeds() {
            // A hair below the limit, where the grip left balances drag (see the module docs).
            assert!(s <= v * (1.0 + 1e-4) && s >= v * (1.0 - 1e-3), "{s} vs {v}");
        }
        let spread = env.max_speed() - env.speeds().iter().copied().fold(f64::INFINITY, f64::min);
        // Constant up to the residual ripple of a 200-point polygon's curvature.
        assert!(spread < 1e-5 * v, "not constant: {spread}");
        assert!((env.lap_time() - TAU * 100.0 / env.speeds()[0]).abs() < 1e-3);
    }

    #[test]
    fn a_wide_circle_is_capped_by_top_speed() {
        let car = VehicleParams::metagrandprix();
        let env = speed_envelope(&circle(2000.0), &car);
        for &s in env.speeds() {
            assert!((s - car.top_speed).abs() < 1e-9, "{s}");
        }
        assert!((env.max_speed() - car.top_speed).abs() < 1e-9);
    }

    /// Every step of the envelope is within the car's limits: at most the cornering limit, no more
    /// acceleration than engine and grip give, no harder braking than grip and drag give.
    fn assert_feasible(track: &Track, car: &VehicleParams, env: &SpeedEnvelope) {
        let pts = track.points();
        let n = pts.len();
        let ds = track.ds();
        assert_eq!(env.speeds().len(), n);
        assert_eq!(env.ds(), ds);
        for i in 0..n {
            let (v0, v1) = (env.speeds()[i], env.speeds()[(i + 1) % n]);
            let (k0, k1) = (pts[i].curvature.abs(), pts[(i + 1) % n].curvature.abs());
            assert!(v0 > 0.0 && v0 <= car.top_speed + 1e-9);
            assert!(v0 * v0 * k0 <= car.grip_lat * (1.0 + 1e-9), "{}: lateral at s = {}", track.name(), pts[i].s);
            let a = (v1 * v1 - v0 * v0) / (2.0 * ds);
            // Limits at the step's mid state, which is where the envelope evaluates them.
            let (vm, km) = (0.5 * (v0 + v1), 0.5 * (k0 + k1));
            let up = car.drive_accel_at(vm).min(car.long_grip_left(vm * vm * km)) - car.drag_decel_at(vm);
            let down = car.long_grip_left(vm * vm * km) + car.drag_decel_at(vm);
            assert!(a <= up + 1e-6, "{}: accelerates {a} > {up} at s = {}", track.name(), pts[i].s);
            assert!(-a <= down + 1e-6, "{}: brakes {} > {down} at s = {}", track.name(), -a, pts[i].s);
        }
    }

    #[test]
    fn the_envelope_respects_the_car_on_every_track() {
        let car = VehicleParams::metagrandprix();
        let builtin = Track::builtin();
        assert_feasible(&builtin, &car, &speed_envelope(&builtin, &car));
        let macau = Track::from_xyyaw_txt("macau", &shared("macau_guia_ref_path.txt"), 10.0).expect("Macau");
        assert_feasible(&macau, &car, &speed_envelope(&macau, &car));
        let tum = VehicleParams::tumftm_racecar();
        for name in ["Budapest", "Monza", "Norisring", "Silverstone", "Spa"] {
            let track = Track::from_tumftm_csv(name, &shared(&format!("tumftm/tracks/{name}.csv"))).expect("track");
            assert_feasible(&track, &tum, &speed_envelope(&track, &tum));
        }
    }

    #[test]
    fn less_grip_is_never_faster() {
        let car = VehicleParams::metagrandprix();
        let track = Track::builtin();
        let full = speed_envelope(&track, &car);
        assert_eq!(full, speed_envelope_scaled(&track, &car, 1.0));
        let mut last = full.clone();
        for scale in [0.9, 0.7, 0.5] {
            let env = speed_envelope_scaled(&track, &car, scale);
            for (a, b) in env.speeds().iter().zip(last.speeds()) {
                assert!(a <= b, "{scale}: {a} > {b}");
            }
            assert!(env.lap_time() > last.lap_time());
            last = env;
        }
        // Out-of-range scales are clamped, never faster than full grip, never a panic.
        assert_eq!(speed_envelope_scaled(&track, &car, 3.0), full);
        for bad in [0.0, -1.0, f64::NAN] {
            let env = speed_envelope_scaled(&track, &car, bad);
            assert_eq!(env, speed_envelope_scaled(&track, &car, MIN_GRIP_SCALE));
            assert!(env.lap_time().is_finite());
        }
    }

    #[test]
    fn braking_and_acceleration_zones_are_monotonic() {
        let car = VehicleParams::metagrandprix();
        let track = Track::builtin();
        let env = speed_envelope(&track, &car);
        let v = env.speeds();
        let n = v.len();
        let slowest = (0..n).min_by(|&a, &b| v[a].total_cmp(&v[b])).expect("points");
        // The slowest point is in the 12 m hairpin, at about sqrt(11 * 12) m/s.
        assert!((track.points()[slowest].curvature - 1.0 / 12.0).abs() < 1e-9);
        assert!((v[slowest] - (car.grip_lat * 12.0).sqrt()).abs() < 0.1, "{}", v[slowest]);
        // Out of Fisherman's to the top of the main straight the speed only rises, from there to
        // Lisboa it only falls.
        let main = track.segments()[0];
        let fastest = (0..main.s_end as usize).max_by(|&a, &b| v[a].total_cmp(&v[b])).expect("points");
        let lisboa = track.segments()[1];
        let lisboa_apex =
            (lisboa.s_start as usize..lisboa.s_end as usize).min_by(|&a, &b| v[a].total_cmp(&v[b])).expect("apex");
        // Fisherman's exit clothoid: its last 15 m.
        let fisherman = track.segments()[track.segments().len() - 1];
        let mut k = fisherman.s_end as usize - 15;
        while k % n != fastest {
            assert!(v[(k + 1) % n] >= v[k % n] - 1e-8, "speed falls at s = {k}");
            k += 1;
        }
        for k in fastest..lisboa_apex {
            assert!(v[k + 1] <= v[k] + 1e-8, "speed rises at s = {k}");
        }
        // Braking from top speed takes roughly v^2 / (2 * (grip + drag)).
        let braking = (fastest..lisboa_apex).find(|&k| v[k] < v[fastest] - 1e-6).map_or(0, |k| lisboa_apex - k) as f64;
        let rough = (v[fastest].powi(2) - v[lisboa_apex].powi(2)) / (2.0 * car.grip_long);
        assert!(braking > 0.7 * rough && braking < 1.2 * rough, "braking {braking} m vs {rough} m");
    }

    #[test]
    fn the_builtin_circuit_reaches_200_kmh() {
        let car = VehicleParams::metagrandprix();
        let track = Track::builtin();
        let env = speed_envelope(&track, &car);
        assert!(env.max_speed() * 3.6 >= 200.0, "top {} km/h", env.max_speed() * 3.6);
        // On both long straights.
        let straights: Vec<_> = track.segments().iter().filter(|g| g.length() > 800.0).collect();
        assert_eq!(straights.len(), 2);
        for g in straights {
            let top = (0..g.length() as usize).map(|k| env.speed_at(g.s_start + k as f64)).fold(0.0, f64::max);
            assert!(top * 3.6 >= 200.0, "{g:?}: {} km/h", top * 3.6);
        }
        let lap = env.lap_time();
        assert!((120.0..150.0).contains(&lap), "lap {lap}");
    }

    #[test]
    fn monza_lap_is_within_10_percent_of_tumftm() {
        let track = Track::from_raceline_csv("Monza", &shared("tumftm/racelines/Monza.csv"), 10.0).expect("Monza");
        let lap = speed_envelope(&track, &VehicleParams::tumftm_racecar()).lap_time();
        assert!((lap - 134.9).abs() <= 0.1 * 134.9, "Monza lap {lap} s");
    }

    #[test]
    fn speed_at_interpolates_and_wraps() {
        let env = SpeedEnvelope::from_speeds(vec![10.0, 20.0, 30.0, 40.0], 2.0).expect("valid");
        assert_eq!(env.length(), 8.0);
        assert_eq!(env.speed_at(0.0), 10.0);
        assert_eq!(env.speed_at(1.0), 15.0);
        assert_eq!(env.speed_at(7.0), 25.0); // between the last point and the first
        assert_eq!(env.speed_at(9.0), 15.0);
        assert_eq!(env.speed_at(-1.0), 25.0);
        assert!(env.speed_at(f64::NAN).is_nan());
        assert_eq!(env.max_speed(), 40.0);
        let lap =
            2.0 * (0.5 * (0.1 + 0.05) + 0.5 * (0.05 + 1.0 / 30.0) + 0.5 * (1.0 / 30.0 + 0.025) + 0.5 * (0.025 + 0.1));
        assert!((env.lap_time() - lap).abs() < 1e-12);
        let stopped = SpeedEnvelope::from_speeds(vec![10.0, 0.0], 1.0).expect("valid");
        assert_eq!(stopped.lap_time(), f64::INFINITY);
        assert!(SpeedEnvelope::from_speeds(vec![], 1.0).is_none());
        assert!(SpeedEnvelope::from_speeds(vec![1.0], 0.0).is_none());
        assert!(SpeedEnvelope::from_speeds(vec![1.0, f64::NAN], 1.0).is_none());
        assert!(SpeedEnvelope::from_speeds(vec![-1.0], 1.0).is_none());
    }

    #[test]
    fn degenerate_cars_do_not_panic() {
        let track = circle(50.0);
        let mut car = VehicleParams::metagrandprix();
        car.grip_lat = 0.0;
        car.mass = 0.0;
        car.drive_accel.clear();
        let env = speed_envelope(&track, &car);
        assert!(env.speeds().iter().all(|v| !v.is_nan()));
        let mut car = VehicleParams::metagrandprix();
        car.top_speed = f64::NAN;
        let _ = speed_envelope(&track, &car).lap_time();
    }
}
