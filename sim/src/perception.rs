//! What the ego's sensors make of the other cars: the true states with seeded errors, as a tracker
//! would report them. Position, heading and speed errors are each a first-order autoregressive process
//! per car (Gaussian, correlated over `correlation_s`, as a tracker's errors are), and a car can go
//! undetected for 0.1-0.5 s at a time. The planner sees these; the world's contact check uses the truth.

use lap_proto::{Obstacle, Vec2};
use serde::Serialize;

use crate::rng::Rng;

/// How wrong the detections are.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PerceptionNoise {
    /// Standard deviation of each position coordinate, m.
    pub position_m: f64,
    /// Standard deviation of the heading, rad.
    pub heading_rad: f64,
    /// Standard deviation of the speed, m/s.
    pub speed_mps: f64,
    /// Share of the time a car goes undetected, in [0, 0.5].
    pub dropped: f64,
    /// The errors' correlation time, s.
    pub correlation_s: f64,
}

impl PerceptionNoise {
    pub const NONE: PerceptionNoise =
        PerceptionNoise { position_m: 0.0, heading_rad: 0.0, speed_mps: 0.0, dropped: 0.0, correlation_s: 0.5 };

    /// Noise at `level` times the default: level 1 is 0.2 m of position, 1 degree of heading and 0.3 m/s
    /// of speed (one standard deviation each), correlated over 0.5 s.
    pub fn at_level(level: f64, dropped: f64) -> Self {
        Self {
            position_m: 0.2 * level,
            heading_rad: 1f64.to_radians() * level,
            speed_mps: 0.3 * level,
            dropped,
            correlation_s: 0.5,
        }
    }

    pub fn is_none(&self) -> bool {
        self.position_m == 0.0 && self.heading_rad == 0.0 && self.speed_mps == 0.0 && self.dropped == 0.0
    }

    pub fn validate(&self) -> Result<(), String> {
        let sigmas = [self.position_m, self.heading_rad, self.speed_mps];
        if sigmas.iter().any(|s| !(s.is_finite() && (0.0..=10.0).contains(s))) {
            return Err(format!("perception noise levels must be within [0, 10] of their units, got {sigmas:?}"));
        }
        if !(0.0..=0.5).contains(&self.dropped) {
            return Err(format!("the share of dropped detections must be within [0, 0.5], got {}", self.dropped));
        }
        if !(self.correlation_s.is_finite() && self.correlation_s > 0.0) {
            return Err(format!("the noise's correlation time must be positive, got {} s", self.correlation_s));
        }
        Ok(())
    }
}

/// One car's current errors.
#[derive(Debug, Clone, Copy, Default)]
struct Errors {
    x: f64,
    y: f64,
    yaw: f64,
    speed: f64,
    /// Undetected until this time, s.
    hidden_until: f64,
}

/// The sensor model: its settings, its generator and each car's current errors (by car id).
#[derive(Debug, Clone)]
pub struct Perception {
    noise: PerceptionNoise,
    rng: Rng,
    errors: Vec<Errors>,
    /// When the errors were last advanced, s.
    last_t: Option<f64>,
}

impl Perception {
    pub fn new(noise: PerceptionNoise, seed: u64) -> Self {
        Self { noise, rng: Rng::new(seed ^ 0x5EE5_0B5E_55ED_0001), errors: Vec::new(), last_t: None }
    }

    /// Turns the true `obstacles` at time `t` s into what the sensors report: errors added, undetected
    /// cars removed. Errors advance once per distinct `t`, for every car whether in range or not, so the
    /// same seed gives the same errors whatever the ego does.
    pub fn sense(&mut self, t: f64, cars: usize, obstacles: &mut Vec<Obstacle>) {
        if self.noise.is_none() {
            return;
        }
        if self.errors.len() < cars {
            self.errors.resize(cars, Errors::default());
        }
        if self.last_t != Some(t) {
            let dt = self.last_t.map_or(0.0, |last| (t - last).max(0.0));
            self.advance(t, dt);
            self.last_t = Some(t);
        }
        let errors = &self.errors;
        obstacles.retain(|o| errors.get(o.id as usize).is_none_or(|e| t >= e.hidden_until));
        for o in obstacles.iter_mut() {
            let Some(e) = errors.get(o.id as usize) else { continue };
            let speed = o.velocity.x.hypot(o.velocity.y);
            let (x, y) = (o.pose.x + e.x, o.pose.y + e.y);
            let yaw = o.pose.yaw + e.yaw;
            let v = (speed + e.speed).max(0.0);
            o.pose = lap_proto::Pose2 { x, y, yaw };
            o.velocity = Vec2 { x: v * yaw.cos(), y: v * yaw.sin() };
        }
    }

    /// Advances every car's errors by `dt` s (the first call draws them from their stationary spread).
    fn advance(&mut self, t: f64, dt: f64) {
        let n = self.noise;
        let rho = if dt > 0.0 { (-dt / n.correlation_s).exp() } else { 0.0 };
        let fresh = (1.0 - rho * rho).sqrt();
        // A dropout lasts 0.3 s on average; they start so that `dropped` of the time is lost.
        let mean_hidden = 0.3;
        let start = if n.dropped > 0.0 { n.dropped / ((1.0 - n.dropped) * mean_hidden) * dt } else { 0.0 };
        for e in &mut self.errors {
            e.x = rho * e.x + fresh * n.position_m * self.rng.normal();
            e.y = rho * e.y + fresh * n.position_m * self.rng.normal();
            e.yaw = rho * e.yaw + fresh * n.heading_rad * self.rng.normal();
            e.speed = rho * e.speed + fresh * n.speed_mps * self.rng.normal();
            let draw = self.rng.unit();
            if t >= e.hidden_until && draw < start {
                e.hidden_until = t + self.rng.range(0.1, 0.5);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lap_proto::{Footprint, Pose2};

    fn car(id: u64, x: f64) -> Obstacle {
        Obstacle {
            id,
            stamp_ns: 0,
            pose: Pose2 { x, y: 0.0, yaw: 0.0 },
            velocity: Vec2 { x: 20.0, y: 0.0 },
            footprint: Footprint::Box { length: 4.69, width: 1.85 },
        }
    }

    #[test]
    fn errors_have_the_stated_spread_and_drops_the_stated_share() {
        let noise = PerceptionNoise::at_level(1.0, 0.05);
        let mut p = Perception::new(noise, 3);
        let (mut sum2, mut seen, mut total) = (0.0, 0usize, 0usize);
        for step in 0..200_000 {
            let mut obstacles = vec![car(1, 100.0)];
            p.sense(step as f64 * 0.01, 2, &mut obstacles);
            total += 1;
            if let Some(o) = obstacles.first() {
                seen += 1;
                sum2 += (o.pose.x - 100.0).powi(2);
            }
        }
        let sigma = (sum2 / seen as f64).sqrt();
        assert!((sigma - 0.2).abs() < 0.02, "position sigma {sigma}");
        let dropped = 1.0 - seen as f64 / total as f64;
        assert!((dropped - 0.05).abs() < 0.015, "dropped {dropped}");
    }

    #[test]
    fn no_noise_is_the_truth_and_the_same_seed_the_same_errors() {
        let mut exact = Perception::new(PerceptionNoise::NONE, 1);
        let mut obstacles = vec![car(1, 10.0)];
        exact.sense(0.0, 2, &mut obstacles);
        assert_eq!(obstacles, vec![car(1, 10.0)]);
        let noise = PerceptionNoise::at_level(2.0, 0.0);
        let (mut a, mut b) = (Perception::new(noise, 9), Perception::new(noise, 9));
        for step in 0..10 {
            let (mut x, mut y) = (vec![car(1, 10.0)], vec![car(1, 10.0)]);
            a.sense(step as f64 * 0.01, 2, &mut x);
            b.sense(step as f64 * 0.01, 2, &mut y);
            assert_eq!(x, y);
            assert_ne!(x, vec![car(1, 10.0)]);
        }
    }
}
