//! What each of the six commands led to from an experience's situation: the oracle's outcome table,
//! kept with the experience. A policy predicts a command's cost in a new scene from the tables of
//! similar situations; an evaluation scores any choice after the fact, against the same table.
//!
//! A table holds, for each command of [`COMMANDS`], its outcome in each of the same sampled futures
//! (common random numbers): the command held for `hold_s`, then `base` for `tail_s` more. A rollout's
//! value ([`Valuation`]) is its progress plus what its speed at the end is worth, less a large penalty for an
//! at-fault contact or leaving the track, less an optional price for the planner's compute time.

use lap_planner::plan::Decision;
use lap_proto::{Mode, SpeedCommand};
use serde::{Deserialize, Serialize};

/// The six commands, in the order ties are broken.
pub const COMMANDS: [Decision; 6] = [
    Decision { mode: Mode::Fd, speed: SpeedCommand::Keep },
    Decision { mode: Mode::Fd, speed: SpeedCommand::Acc },
    Decision { mode: Mode::Fd, speed: SpeedCommand::Dec },
    Decision { mode: Mode::Sa, speed: SpeedCommand::Keep },
    Decision { mode: Mode::Sa, speed: SpeedCommand::Acc },
    Decision { mode: Mode::Sa, speed: SpeedCommand::Dec },
];

/// The index of `(mode, speed)` in [`COMMANDS`].
pub fn command_index(mode: Mode, speed: SpeedCommand) -> usize {
    COMMANDS.iter().position(|c| c.mode == mode && c.speed == speed).unwrap_or(0)
}

/// What one command led to in one future. Its JSON is an array (a table holds hundreds):
/// `[progress_m, end_speed, contacts, at_fault, off_track, min_clearance_m or null, failed_plans, cpu_ms]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "OutcomeRow", into = "OutcomeRow")]
pub struct Outcome {
    pub progress_m: f64,
    pub end_speed: f64,
    /// The ego's contacts, those that were its fault, and its departures from the track.
    pub contacts: u32,
    pub at_fault: u32,
    pub off_track: u32,
    /// The smallest exact distance between the ego's footprint and another car's, m (none: no car came
    /// within 30 m).
    pub min_clearance_m: Option<f64>,
    /// Plans that failed the exact safety check.
    pub failed_plans: u32,
    /// The planner's compute time over the rollout by its clock (the wall clock), ms.
    pub cpu_ms: f64,
}

type OutcomeRow = (f64, f64, u32, u32, u32, Option<f64>, u32, f64);

impl From<OutcomeRow> for Outcome {
    fn from(r: OutcomeRow) -> Self {
        let (progress_m, end_speed, contacts, at_fault, off_track, min_clearance_m, failed_plans, cpu_ms) = r;
        Self { progress_m, end_speed, contacts, at_fault, off_track, min_clearance_m, failed_plans, cpu_ms }
    }
}

impl From<Outcome> for OutcomeRow {
    fn from(o: Outcome) -> Self {
        (o.progress_m, o.end_speed, o.contacts, o.at_fault, o.off_track, o.min_clearance_m, o.failed_plans, o.cpu_ms)
    }
}

impl Outcome {
    /// Neither an at-fault contact nor an off-track.
    pub fn clean(&self) -> bool {
        self.at_fault == 0 && self.off_track == 0
    }
}

/// One situation's table and how it was rolled out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Outcomes {
    /// The command's hold and the base policy's tail after it, s.
    pub hold_s: f64,
    pub tail_s: f64,
    pub base_mode: Mode,
    pub base_speed: SpeedCommand,
    /// How often the rollouts' planner replanned, Hz.
    pub plan_hz: f64,
    /// For each command of [`COMMANDS`], its outcome in each future (the same futures in every row).
    pub rows: Vec<Vec<Outcome>>,
}

impl Outcomes {
    /// Why the table cannot be used, if it cannot.
    pub fn check(&self) -> Result<(), String> {
        let futures = self.rows.first().map_or(0, Vec::len);
        if self.rows.len() != COMMANDS.len() || futures == 0 || self.rows.iter().any(|r| r.len() != futures) {
            let lengths: Vec<usize> = self.rows.iter().map(Vec::len).collect();
            return Err(format!("{} rows of {lengths:?} futures, not {} rows of one length >= 1", lengths.len(), 6));
        }
        let finite = [self.hold_s, self.tail_s, self.plan_hz].iter().all(|v| v.is_finite() && *v >= 0.0)
            && self.rows.iter().flatten().all(|o| {
                [o.progress_m, o.end_speed, o.cpu_ms].iter().all(|v| v.is_finite())
                    && o.min_clearance_m.is_none_or(f64::is_finite)
            });
        if !finite {
            return Err("a value is not finite, or a time is negative".into());
        }
        Ok(())
    }

    /// Futures per command.
    pub fn futures(&self) -> usize {
        self.rows.first().map_or(0, Vec::len)
    }

    /// Each command's mean value over the futures, m.
    pub fn means(&self, value: &Valuation) -> Vec<f64> {
        self.rows.iter().map(|row| row.iter().map(|o| value.of(o)).sum::<f64>() / row.len().max(1) as f64).collect()
    }

    /// Each command's share of futures with an at-fault contact or an off-track.
    pub fn trouble(&self) -> Vec<f64> {
        self.rows.iter().map(|row| row.iter().filter(|o| !o.clean()).count() as f64 / row.len().max(1) as f64).collect()
    }
}

/// What a rollout is worth (see the module docs), m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Valuation {
    /// What a m/s of speed at the end is worth, s (the distance it covers in that time).
    pub speed_weight_s: f64,
    /// The penalty of an at-fault contact or an off-track, m.
    pub penalty_m: f64,
    /// The price of a ms of the planner's compute time, m (0: compute is free).
    pub cpu_price_m_per_ms: f64,
}

impl Default for Valuation {
    fn default() -> Self {
        Self { speed_weight_s: 1.0, penalty_m: 1000.0, cpu_price_m_per_ms: 0.0 }
    }
}

impl Valuation {
    /// A rollout's value, m.
    pub fn of(&self, o: &Outcome) -> f64 {
        o.progress_m + self.speed_weight_s * o.end_speed
            - self.penalty_m * f64::from(o.at_fault + o.off_track)
            - self.cpu_price_m_per_ms * o.cpu_ms
    }
}

/// Each of `means`' shortfall against the best of them, as a share of the best (at least 1 m).
pub fn regrets(means: &[f64]) -> Vec<f64> {
    let best = means.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    means.iter().map(|m| (best - m) / best.abs().max(1.0)).collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A table of `rows` as the shipped oracle makes them: 1 s held, fd/keep for 2 s, planning at 25 Hz.
    pub(crate) fn table(rows: Vec<Vec<Outcome>>) -> Outcomes {
        Outcomes { hold_s: 1.0, tail_s: 2.0, base_mode: Mode::Fd, base_speed: SpeedCommand::Keep, plan_hz: 25.0, rows }
    }

    fn outcome(progress_m: f64, end_speed: f64, at_fault: u32) -> Outcome {
        Outcome {
            progress_m,
            end_speed,
            contacts: at_fault,
            at_fault,
            off_track: 0,
            min_clearance_m: None,
            failed_plans: 0,
            cpu_ms: 2.0,
        }
    }

    #[test]
    fn values_means_trouble_and_regrets_on_hand_worked_numbers() {
        let value = Valuation { cpu_price_m_per_ms: 0.5, ..Valuation::default() };
        // 100 m + 1 s x 20 m/s - 0.5 x 2 ms = 119 m; with a contact, 1000 m less.
        assert_eq!(value.of(&outcome(100.0, 20.0, 0)), 119.0);
        assert_eq!(value.of(&outcome(100.0, 20.0, 1)), -881.0);
        let mut rows = vec![vec![outcome(100.0, 20.0, 0), outcome(90.0, 20.0, 0)]; 6];
        rows[4][1] = outcome(90.0, 20.0, 1);
        let table = table(rows);
        assert_eq!(table.check(), Ok(()));
        let means = table.means(&value);
        assert_eq!((means[0], means[4]), (114.0, -386.0));
        assert_eq!(table.trouble()[4], 0.5);
        let r = regrets(&means);
        assert_eq!(r[0], 0.0);
        assert!((r[4] - 500.0 / 114.0).abs() < 1e-12);
        assert_eq!(regrets(&[0.5, 0.0]), [0.0, 0.5], "a best under 1 m counts as 1 m");
        let ragged = Outcomes { rows: vec![vec![outcome(1.0, 1.0, 0)]; 5], ..table.clone() };
        assert!(ragged.check().expect_err("five rows").contains("5 rows"));
        assert_eq!(command_index(Mode::Sa, SpeedCommand::Acc), 4);
        let json = serde_json::to_string(&table.rows[4][1]).expect("json");
        assert_eq!(json, "[90.0,20.0,1,1,0,null,0,2.0]");
        assert_eq!(serde_json::from_str::<Outcome>(&json).expect("read back"), table.rows[4][1]);
    }
}
