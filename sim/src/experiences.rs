//! The hindsight oracle's experiences: the seed of the switcher's database U and the test split.
//!
//! A situation (`situations`) is branched: each command's outcome over sampled futures (`outcomes`)
//! becomes the experience's table. The experience's command is the
//! one of best mean value, and its texts summarise the table; a policy or an evaluation uses the table
//! itself.

use lap_proto::SceneSnapshot;
use lap_switcher::experience::Experience;
use lap_switcher::outcome::COMMANDS;

use crate::outcomes::{OutcomeConfig, Table, label, score};

/// Situation `table.seed`, taken as `scene`, as an experience (id `seed`) carrying its table.
pub fn experience(config: &OutcomeConfig, table: Table, scene: &SceneSnapshot) -> Experience {
    let scored = score(&config.value, config.tie_share, &table.outcomes);
    let description = lap_switcher::scene::describe(scene);
    let best = COMMANDS[scored.best];
    let means: Vec<String> =
        COMMANDS.iter().zip(&scored.mean).map(|(c, m)| format!("{} {m:+.1} m", label(*c))).collect();
    let ties: Vec<String> = scored.ties.iter().map(|&k| label(COMMANDS[k])).collect();
    let futures = table.outcomes.futures();
    let row = &table.outcomes.rows[scored.best];
    let mean = |f: &dyn Fn(&lap_switcher::outcome::Outcome) -> f64| row.iter().map(f).sum::<f64>() / futures as f64;
    let trouble = row.iter().filter(|o| !o.clean()).count();
    Experience {
        id: table.seed,
        situation: description.text,
        features: description.features.to_vec(),
        mode: best.mode,
        speed: best.speed,
        rationale: format!(
            "mean value (progress + {} s x the speed at the end) over {futures} futures ({:.1} s held, then {} for {:.1} s): {}; tied with the best: {}",
            config.value.speed_weight_s,
            config.hold_s,
            label(config.base),
            config.tail_s,
            means.join(", "),
            ties.join(" ")
        ),
        outcome: format!(
            "{}: {:+.1} m, {:.1} m/s at the end, {}",
            label(best),
            mean(&|o| o.progress_m),
            mean(&|o| o.end_speed),
            match trouble {
                0 => "no contact".to_string(),
                n if scored.no_clean_command() =>
                    format!("trouble in {n} of {futures} futures (every command had some)"),
                n => format!("trouble in {n} of {futures} futures"),
            }
        ),
        provenance: format!(
            "oracle {} seed {} s={:.0} m, {} cars seen",
            config.oracle.race.track.name(),
            table.seed,
            scene.track.s,
            scene.obstacles.len()
        ),
        outcomes: Some(table.outcomes),
    }
}

/// The track an oracle experience was drawn on, from its provenance.
pub fn track_of(e: &Experience) -> Option<&str> {
    e.provenance.strip_prefix("oracle ")?.split(" seed ").next()
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use lap_planner::track::Track;

    use super::*;
    use crate::situations::OracleConfig;

    #[test]
    fn an_experience_carries_its_table_and_names_its_best_command() {
        let oracle = OracleConfig { samples: 2, ..OracleConfig::shipped(Arc::new(Track::builtin())) };
        let config = OutcomeConfig { futures: 2, hold_s: 0.5, tail_s: 0.5, ..OutcomeConfig::new(oracle) };
        let made = crate::outcomes::tables(&config, 2, &[], |_, _| {}).expect("runs");
        assert_eq!(made.iter().map(|(t, _)| t.seed).collect::<Vec<_>>(), [1, 2]);
        for (table, scene) in made {
            let e = experience(&config, table.clone(), &scene);
            e.validate().expect("valid");
            let scored = score(&config.value, config.tie_share, &table.outcomes);
            assert_eq!((e.mode, e.speed), (COMMANDS[scored.best].mode, COMMANDS[scored.best].speed));
            assert!(e.rationale.matches(" m").count() >= 6 && e.outcome.starts_with(&label(COMMANDS[scored.best])));
            assert_eq!(track_of(&e), Some("builtin"), "{}", e.provenance);
            assert_eq!(e.outcomes.as_ref(), Some(&table.outcomes));
            let line = serde_json::to_string(&e).expect("json");
            assert!(line.starts_with(r#"{"schema":2,"#), "{line}");
            assert_eq!(serde_json::from_str::<Experience>(&line).expect("read back"), e);
        }
    }
}
