//! The LLM-switched LAP planner in the simulator, with switcher-svc's real engine (retrieval from the
//! shipped experiences, the local LLM server on loopback), and the evaluation built on it.

use std::sync::Arc;

use lap_planner::track::Track;
use lap_sim::commonroad::CommonRoadPlanner;
use lap_sim::eval::{Judged, Oracles, TEST_SPLIT, parse, policy_figures};
use lap_sim::experiments::Entrant;
use lap_sim::overtake::{self, OvertakeConfig};
use lap_sim::report::{AllConfig, all};
use lap_sim::setup::{PlannerKind, RaceConfig};
use lap_sim::switcher::{Switcher, SwitcherSetup};
use lap_sim::traffic::{TrafficConfig, TrafficModel};
use lap_switcher::outcome::Valuation;
use lap_switcher::policy::PolicyKind;

fn overtake_with(setup: &SwitcherSetup, opponents: usize, runs: usize) -> overtake::OvertakeResult {
    let mut config = OvertakeConfig::new(Arc::new(Track::builtin()), PlannerKind::Lap, opponents);
    config.runs = runs;
    config.switcher = Some(Arc::new(Switcher::new(setup).expect("the switcher starts")));
    overtake::run(&config).expect("valid settings")
}

#[test]
fn lap_overtakes_on_the_rag_switchers_decisions() {
    let result = overtake_with(&SwitcherSetup::default(), 3, 2);
    assert_eq!(result.switcher, Some(PolicyKind::Rag));
    for run in &result.outcomes {
        let plans = &run.plans;
        // A scene at least every second, each answered at once and applied.
        assert!(plans.decisions as f64 >= run.time_s.floor(), "{run:?}");
        assert_eq!((plans.decisions_dropped, plans.decision_fallbacks), (0, 0), "{run:?}");
        assert_eq!(plans.unsafe_plans, 0, "{run:?}");
    }
    let sa: u64 = result.outcomes.iter().map(|r| r.plans.sa).sum();
    let all: u64 = result.outcomes.iter().map(|r| r.plans.plans).sum();
    assert!(sa > 0 && sa < all, "the switcher chose both modes: {sa} SA plans of {all}");
}

#[test]
fn lap_with_a_fixed_switcher_drives_its_one_command() {
    for command in ["sa/acc", "fd/acc"] {
        let fixed = Some(command.parse().expect("a command"));
        let result =
            overtake_with(&SwitcherSetup { policy: PolicyKind::Fixed, fixed, ..SwitcherSetup::default() }, 2, 2);
        assert_eq!((result.switcher, result.fixed), (Some(PolicyKind::Fixed), fixed));
        for run in &result.outcomes {
            let plans = &run.plans;
            assert!(plans.decisions as f64 >= run.time_s.floor(), "{command}: {run:?}");
            assert_eq!((plans.decisions_dropped, plans.decision_fallbacks, plans.replaced), (0, 0, 0), "{run:?}");
            // Each plan timed, each decision too.
            assert!(run.compute.planner_ns > 0 && run.compute.switcher_ns > 0, "{run:?}");
            if command == "sa/acc" {
                assert_eq!(plans.sa, plans.plans, "every plan SA's: {run:?}");
            } else {
                // FD, but for the arbiter's safety overrides to SA among the cars.
                assert!(plans.sa < plans.plans && (plans.sa == 0 || plans.overrides > 0), "{run:?}");
            }
        }
    }
}

#[test]
fn lap_races_on_a_real_language_models_decisions() {
    // Each decision lands 3 s after its scene whatever the model took, and the server reads every prompt
    // whole (no cached prefix to change its rounding): the race repeats on a quiet or a loaded machine.
    let setup = SwitcherSetup {
        policy: PolicyKind::Llm,
        model: Some(lap_cli::llm::served(crate::switcher::llm_server(), true).expect("the server's model")),
        latency_s: Some(3.0),
        decision_max_age_s: 5.0,
        ..SwitcherSetup::default()
    };
    let track = Track::load(&crate::shared("tracks/tumftm/tracks/Norisring.csv"), 10.0).expect("loads");
    let mut config = RaceConfig::new(Arc::new(track));
    config.planner = PlannerKind::Lap;
    config.traffic = TrafficConfig { count: 3, seed: 5, ..TrafficConfig::default() };
    config.switcher = Some(Arc::new(Switcher::new(&setup).expect("the switcher starts")));
    let (result, _) = lap_sim::race::run(&config, |_| {}).expect("valid settings");
    let plans = &result.plans;
    assert!(result.completed, "{result:?}");
    assert_eq!((result.collisions, result.off_track_events, plans.unsafe_plans), (0, 0, 0), "{result:?}");
    assert!(result.cpu_s_per_lap.is_some_and(|s| s > 0.0 && s < result.wall_s), "{result:?}");
    // One scene in flight at a time, each answered 3 s later and applied.
    let lap = result.lap_time_s.unwrap_or(0.0);
    assert!(plans.decisions as f64 >= lap / 3.0 - 1.0 && plans.decisions_dropped == 0, "{result:?}");
    // The small model now and then answers outside the schema; the retrieved vote stands in, counted.
    assert!(2 * plans.decision_fallbacks <= plans.decisions, "most decisions are the model's own: {result:?}");
    // What `lap race` prints of it.
    let summary = result.to_string();
    let sa = format!("SA in {:.0} % of {} plans", 100.0 * plans.sa as f64 / plans.plans as f64, plans.plans);
    let decisions =
        format!("{} decisions applied, 0 dropped, {} from a fallback", plans.decisions, plans.decision_fallbacks);
    for line in ["lap (llm) on Norisring, 3 background cars (idm-mobil), seed 5, 1 lap: completed", &sa, &decisions] {
        assert!(summary.contains(line), "{line:?} in {summary}");
    }
}

#[test]
fn lap_keeps_clear_of_the_other_cars_whatever_its_switcher_answers() {
    // A switcher answering at random, its answers landing half a second to 7 s after their scenes, on
    // Norisring among lane-keepers: its hairpin is where a raised target on a braking stretch, or a car
    // drifting to the inside, once made LAP touch a car. Every plan must pass the exact check.
    let track = Arc::new(Track::load(&crate::shared("tracks/tumftm/tracks/Norisring.csv"), 10.0).expect("loads"));
    for latency in [0.5, 3.0, 5.0, 7.0] {
        let setup = SwitcherSetup {
            policy: PolicyKind::Random,
            latency_s: Some(latency),
            decision_max_age_s: latency + 2.0,
            ..SwitcherSetup::default()
        };
        let mut config = RaceConfig::new(track.clone());
        config.planner = PlannerKind::Lap;
        config.traffic =
            TrafficConfig { count: 3, seed: 5, model: TrafficModel::LaneKeeping, ..TrafficConfig::default() };
        config.switcher = Some(Arc::new(Switcher::new(&setup).expect("the switcher starts")));
        let (result, _) = lap_sim::race::run(&config, |_| {}).expect("valid settings");
        let plans = &result.plans;
        assert!(result.completed && plans.decisions > 5, "{latency} s: {result:?}");
        assert_eq!(
            (result.collisions, result.off_track_events, plans.unsafe_plans),
            (0, 0, 0),
            "{latency} s: {result:?}"
        );
    }
}

#[test]
fn the_llm_policy_needs_a_server_and_the_lap_planner_a_switcher() {
    let err =
        Switcher::new(&SwitcherSetup { policy: PolicyKind::Llm, ..SwitcherSetup::default() }).expect_err("no server");
    assert!(err.to_string().contains("--llm"), "{err}");
    let config = OvertakeConfig::new(Arc::new(Track::builtin()), PlannerKind::Lap, 1);
    let err = overtake::run(&config).expect_err("no switcher");
    assert!(err.to_string().contains("switcher is not set"), "{err}");
}

/// The first `n` scenes of the shipped test split (the built-in circuit's), scored.
fn judged(n: usize) -> Judged {
    let test: Vec<_> = parse(TEST_SPLIT).expect("the shipped split parses").into_iter().take(n).collect();
    Judged::new(test, &Valuation::default(), lap_sim::outcomes::TIE_SHARE).expect("tables")
}

#[test]
fn policies_are_scored_on_the_shipped_test_split_through_the_engine() {
    let (test, oracles) = (judged(30), Oracles::shipped(None));
    let score = |policy, top_k| {
        let setup = SwitcherSetup { policy, top_k, ..SwitcherSetup::default() };
        policy_figures(&setup, &oracles, &test).expect("scores")
    };
    let (rule, rag, without) = (score(PolicyKind::Rule, 5), score(PolicyKind::Rag, 5), score(PolicyKind::Rag, 0));
    for p in [&rule, &rag, &without] {
        assert_eq!(p.scenes, test.scenes.len());
        assert!(p.regret.low <= p.regret.mean && p.regret.mean <= p.regret.high, "{p:?}");
        assert!((0.0..=1.0).contains(&p.accuracy) && p.decision_ms.is_some(), "{p:?}");
    }
    assert_eq!(rag.fallbacks, 0, "every scene retrieved experiences");
    // Without retrieval the rag policy falls back to the rules on every scene: the same choices.
    assert_eq!((without.fallbacks, without.regret.mean), (test.scenes.len(), rule.regret.mean));
    // A test experience that is not the situation its id draws is refused.
    let mut wrong = judged(1);
    wrong.scenes[0].0.id += 1;
    let err = policy_figures(&SwitcherSetup::default(), &oracles, &wrong).expect_err("a wrong id");
    assert!(err.to_string().contains("is not situation"), "{err}");
}

#[test]
fn eval_all_writes_the_results_the_report_and_the_plots() {
    let out = std::env::temp_dir().join(format!("lap-eval-all-{}", std::process::id()));
    // The CommonRoad benchmark over a folder of one shared scenario (linked, not copied).
    let scenarios = out.join("scenarios");
    std::fs::create_dir_all(&scenarios).expect("a temporary folder");
    std::os::unix::fs::symlink(crate::shared("commonroad/ZAM_Over-1_1.xml"), scenarios.join("ZAM_Over-1_1.xml"))
        .expect("links");
    let track = Arc::new(Track::load(&crate::shared("tracks/tumftm/tracks/Norisring.csv"), 10.0).expect("loads"));
    let mut race = RaceConfig::new(track.clone());
    race.traffic = TrafficConfig { count: 3, seed: 5, ..TrafficConfig::default() };
    race.record = true;
    let mut overtake = OvertakeConfig::new(track, PlannerKind::Fd, 1);
    overtake.runs = 1;
    let config = AllConfig {
        race,
        race_entrants: vec![
            Entrant::fixed(PlannerKind::Fd),
            Entrant::lap(SwitcherSetup::default()),
            Entrant::fixed(PlannerKind::Optimistic),
        ],
        overtake,
        overtake_entrants: vec![Entrant::fixed(PlannerKind::Fd), Entrant::lap(SwitcherSetup::default())],
        opponents: vec![1, 2],
        switchers: vec![SwitcherSetup { policy: PolicyKind::Rule, ..SwitcherSetup::default() }],
        oracles: Oracles::shipped(None),
        test: judged(5),
        threads: 2,
        commonroad: Some(scenarios.clone()),
        checker: Some(crate::python::commonroad_python().to_path_buf()),
        command: "lap eval all --out OUT".into(),
        report: Some(out.join("evaluation.md")),
    };
    let results = all(&config, &out).expect("runs");
    let names: Vec<&str> = results.race.rows.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, ["fd", "lap (rag)", "optimistic"]);
    let optimistic = &results.race.rows[2];
    assert_eq!(
        (optimistic.race.traffic, optimistic.lap_time_vs_optimistic),
        (0, Some(1.0)),
        "the bound has no traffic"
    );
    assert!(results.race.rows[1].race.plans.decisions > 0, "{:?}", results.race.rows[1]);
    assert_eq!(results.overtake.rows.len(), 4, "two planners at two group sizes");
    let report = std::fs::read_to_string(out.join("report.md")).expect("the report");
    assert!(report.contains("| lap (rag) |") && report.contains("| rule | "), "{report}");
    assert!(report.starts_with("# LAP evaluation\n\nWritten by `lap eval all --out OUT` in "), "{report}");
    assert_eq!(std::fs::read_to_string(out.join("evaluation.md")).expect("the second copy"), report);
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("results.json")).expect("the results")).expect("JSON");
    assert_eq!(json["overtake"]["rows"][3]["result"]["opponents"], 2);
    // LAP, FD and SA each solve ZAM_Over-1_1, and the checker accepts each solution.
    let valid: Vec<_> = results.commonroad.iter().map(|b| (b.planner, b.reached, b.valid)).collect();
    let planners = [CommonRoadPlanner::Lap, CommonRoadPlanner::Fd, CommonRoadPlanner::Sa];
    assert_eq!(valid, planners.map(|p| (p, 1, Some(1))), "{report}");
    assert!(report.contains("## CommonRoad\n\n") && report.contains("\n\n| planner | scenarios |"), "{report}");
    assert!(report.contains("\n| lap | 1 | 1 | 1 | 1 of 1 |\n"), "{report}");
    assert!(report.contains("\n| `ZAM_Over-1_1` | reached"), "{report}");
    assert!(out.join("commonroad/lap/ZAM_Over-1_1.solution.xml").exists());
    for plot in ["race.png", "lap-times.png", "overtake.png", "switcher.png"] {
        let bytes = std::fs::read(out.join(plot)).expect(plot);
        assert!(bytes.starts_with(b"\x89PNG") && bytes.len() > 10_000, "{plot}: {} bytes", bytes.len());
    }
    std::fs::remove_dir_all(&out).expect("cleaned up");
}
