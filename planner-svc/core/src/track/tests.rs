use std::f64::consts::{PI, TAU};
use std::path::{Path, PathBuf};

use proptest::prelude::*;

use super::builtin::{Geom, Layout, PIECES};
use super::*;

fn shared(rel: &str) -> PathBuf {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/tracks")).join(rel)
}

fn read_shared(rel: &str) -> String {
    std::fs::read_to_string(shared(rel)).expect("shared track data is readable")
}

fn macau() -> Track {
    Track::load(&shared("macau_guia_ref_path.txt"), 10.0).expect("Macau path loads")
}

/// A circle of radius `r` through `n` points as a race-line CSV, anticlockwise.
fn circle_csv(r: f64, n: usize) -> String {
    let mut text = String::from("# x_m,y_m\n");
    for k in 0..n {
        let a = TAU * k as f64 / n as f64;
        text.push_str(&format!("{},{}\n", r * a.cos(), r * a.sin()));
    }
    text
}

// ---------------------------------------------------------------- built-in circuit

#[test]
fn builtin_closes_exactly_in_position_and_heading() {
    let layout = Layout::solve();
    let count = (layout.length() / TRACK_DS).round() as usize;
    let (points, ds, end) = layout.sample(count);
    assert!(end.0.hypot(end.1) < 1e-6, "end position {end:?}");
    assert!((end.2 - TAU).abs() < 1e-9, "end heading {}", end.2);
    // The last point joins the first with an ordinary step.
    let (a, b) = (points[points.len() - 1], points[0]);
    assert!(((b.x - a.x).hypot(b.y - a.y) - ds).abs() < 1e-3);
    let track = Track::builtin();
    assert_eq!(track.name(), "builtin");
    assert!((track.ds() - TRACK_DS).abs() < 1e-3);
    assert!((track.length() - layout.length()).abs() < 1e-9);
}

#[test]
fn builtin_matches_its_design() {
    let layout = Layout::solve();
    let track = Track::builtin();
    let length = track.length();
    assert!((4500.0..=6000.0).contains(&length), "length {length}");
    let (main, reservoir) = (layout.solved[0], layout.solved[1]);
    assert!(main >= 1400.0, "main straight {main}");
    assert!(reservoir >= 800.0, "second straight {reservoir}");
    assert!((layout.closing_angle.to_degrees() - 90.0).abs() < 1.0);
    // Anticlockwise: the curvature integrates to +one turn.
    let turn: f64 = track.points().iter().map(|p| p.curvature * track.ds()).sum();
    assert!((turn - TAU).abs() < 1e-3, "total turn {turn}");
    // Every arc keeps a constant-radius body (transition shorter than the arc).
    for p in PIECES {
        if let Geom::Arc { radius, angle, transition } = p.geom {
            assert!(angle.to_radians().abs() * radius > transition, "{}", p.name);
        }
    }
    // The hairpin: 10-14 m radius, about 180 degrees, in one segment.
    let hairpin = track.segments().iter().find(|g| g.max_curvature.abs() > 1.0 / 14.0).expect("a hairpin segment");
    assert!(hairpin.max_curvature.abs() <= 1.0 / 10.0);
    let hairpin_turn = turn_over(&track, hairpin);
    assert!((hairpin_turn.abs() - PI).abs() < 0.05, "hairpin turns {hairpin_turn}");
    // A fast sweeper: a curve of radius >= 150 m over >= 150 m.
    assert!(
        track
            .segments()
            .iter()
            .any(|g| g.kind != SegmentKind::Straight && g.max_curvature.abs() <= 1.0 / 150.0 && g.length() >= 150.0)
    );
    // A chicane: a right curve directly followed by a left one (or the reverse), both short.
    let segs = track.segments();
    assert!(segs.windows(2).any(|w| {
        let turns = [w[0].kind, w[1].kind];
        (turns == [SegmentKind::RightCurve, SegmentKind::LeftCurve]
            || turns == [SegmentKind::LeftCurve, SegmentKind::RightCurve])
            && w[0].length() < 80.0
            && w[1].length() < 80.0
    }));
}

fn turn_over(track: &Track, g: &Segment) -> f64 {
    let n = (g.length() / track.ds()).round() as usize;
    (0..n).map(|k| track.sample(g.s_start + (k as f64 + 0.5) * track.ds()).curvature * track.ds()).sum()
}

#[test]
fn builtin_widths_are_8_and_12_m_with_smooth_transitions() {
    let track = Track::builtin();
    let total: Vec<f64> = track.points().iter().map(|p| p.width_left + p.width_right).collect();
    let min = total.iter().copied().fold(f64::INFINITY, f64::min);
    let max = total.iter().copied().fold(0.0, f64::max);
    assert!((min - 8.0).abs() < 1e-9 && (max - 12.0).abs() < 1e-9, "{min} {max}");
    for p in track.points() {
        assert!((p.width_left - p.width_right).abs() < 1e-12);
    }
    // Every change from one width to the other takes at least 20 m.
    let n = total.len();
    let mut k = 0;
    let mut transitions = 0;
    while k < n {
        if total[k] > 8.0 + 1e-6 && total[k] < 12.0 - 1e-6 {
            let start = k;
            while k < n && total[k] > 8.0 + 1e-6 && total[k] < 12.0 - 1e-6 {
                k += 1;
            }
            let len = (k - start) as f64 * track.ds();
            assert!(len >= 20.0, "width transition of {len} m at s = {}", start as f64 * track.ds());
            transitions += 1;
        }
        k += 1;
    }
    assert_eq!(transitions, 2);
    // The narrow part is the twisty section that contains the hairpin.
    let hairpin = track.segments().iter().find(|g| g.max_curvature.abs() > 1.0 / 14.0).expect("hairpin");
    let mid = track.sample(0.5 * (hairpin.s_start + hairpin.s_end));
    assert!((mid.width_left + mid.width_right - 8.0).abs() < 1e-9);
    assert!((track.sample(100.0).width_left * 2.0 - 12.0).abs() < 1e-9);
}

/// No two points more than `apart` m apart along the loop are closer than `min` m in space.
fn assert_no_self_intersection(track: &Track, apart: f64, min: f64) {
    let pts = track.points();
    let n = pts.len();
    let skip = (apart / track.ds()).ceil() as usize;
    for i in 0..n {
        for j in i + skip..n {
            if n - (j - i) < skip {
                continue;
            }
            let d = (pts[i].x - pts[j].x).hypot(pts[i].y - pts[j].y);
            assert!(d >= min, "{}: s = {} and {} are {d} m apart", track.name(), pts[i].s, pts[j].s);
        }
    }
}

#[test]
fn builtin_does_not_cross_itself() {
    assert_no_self_intersection(&Track::builtin(), 50.0, 15.0);
}

#[test]
fn builtin_segmentation_recovers_its_pieces() {
    let layout = Layout::solve();
    let track = Track::builtin();
    let starts = layout.piece_starts();
    // Consecutive arcs of the same direction would merge; the table has none.
    let segs = track.segments();
    assert!(segs.len().abs_diff(PIECES.len()) <= 2, "{} segments for {} pieces", segs.len(), PIECES.len());
    for (i, p) in PIECES.iter().enumerate() {
        let mid = 0.5 * (starts[i] + starts[i + 1]);
        let want = match p.geom {
            Geom::Straight(_) | Geom::Solved => SegmentKind::Straight,
            Geom::Arc { angle, .. } if angle > 0.0 => SegmentKind::LeftCurve,
            Geom::Arc { .. } => SegmentKind::RightCurve,
            Geom::ClosingArc { .. } => SegmentKind::LeftCurve,
        };
        let g = track.segment_at(mid);
        assert_eq!(g.kind, want, "{} at s = {mid}", p.name);
        if let Geom::Straight(len) = p.geom {
            // A straight segment spans its piece, up to the clothoid tails of its neighbours.
            assert!(g.length() >= len - 1.0, "{}: segment {g:?}", p.name);
        }
    }
    // The main straight is one segment through the start line.
    let first = &segs[0];
    assert_eq!(first.kind, SegmentKind::Straight);
    assert!(first.s_start <= 0.0 && first.length() >= layout.solved[0]);
}

// ---------------------------------------------------------------- segmentation invariants

fn assert_segments_cover(track: &Track) {
    let segs = track.segments();
    assert!(!segs.is_empty());
    assert!(segs[0].s_start <= 0.0 && segs[0].s_end > 0.0, "{:?}", segs[0]);
    for w in segs.windows(2) {
        assert_eq!(w[0].s_end, w[1].s_start);
        assert!(w[0].kind != w[1].kind, "{w:?}");
    }
    let last = segs[segs.len() - 1];
    assert!((last.s_end - (segs[0].s_start + track.length())).abs() < 1e-6);
    for g in segs {
        assert!(g.s_end > g.s_start);
        let protected = g.kind != SegmentKind::Straight && turn_over(track, g).abs() >= MIN_CORNER_ANGLE;
        assert!(g.length() >= MIN_SEGMENT_LENGTH - 1e-9 || protected || segs.len() == 1, "{}: {g:?}", track.name());
    }
    // segment_at agrees with a linear scan, including before the line and past the end.
    for k in 0..200 {
        let s = k as f64 * track.length() / 200.0 + 0.3;
        let g = track.segment_at(s);
        let w = track.wrap_s(s);
        let inside = (g.s_start..g.s_end).contains(&w) || (g.s_start..g.s_end).contains(&(w - track.length()));
        assert!(inside, "s {s} in {g:?}");
    }
    assert_eq!(track.segment_at(-0.5), track.segment_at(track.length() - 0.5));
}

#[test]
fn segments_cover_the_loop_on_every_track() {
    assert_segments_cover(&Track::builtin());
    assert_segments_cover(&macau());
    for name in ["Budapest", "Monza", "Norisring", "Silverstone", "Spa"] {
        assert_segments_cover(&Track::load(&shared(&format!("tumftm/tracks/{name}.csv")), 10.0).expect("loads"));
    }
}

#[test]
fn a_circle_is_one_curve() {
    let track = Track::from_raceline_csv("circle", &circle_csv(100.0, 120), 10.0).expect("circle");
    assert_eq!(track.segments().len(), 1);
    let g = track.segments()[0];
    assert_eq!((g.kind, g.s_start, g.s_end), (SegmentKind::LeftCurve, 0.0, track.length()));
    assert!((g.max_curvature - 0.01).abs() < 1e-4);
    assert!((track.length() - TAU * 100.0).abs() < 0.01, "{}", track.length());
    for p in track.points() {
        assert!((p.curvature - 0.01).abs() < 1e-5, "{p:?}");
        assert!((p.x.hypot(p.y) - 100.0).abs() < 1e-3);
    }
}

#[test]
fn max_curvature_ahead_matches_a_scan() {
    let track = Track::builtin();
    let scan = |s: f64, preview: f64| {
        let steps = (preview / 0.05).ceil() as usize;
        (0..=steps)
            .map(|k| track.sample(s + preview * k as f64 / steps.max(1) as f64).curvature)
            .fold(0.0, |a: f64, b: f64| if b.abs() > a.abs() { b } else { a })
    };
    for k in 0..300 {
        let s = k as f64 * 18.7 - 40.0;
        for preview in [0.0, 0.4, 3.0, 57.3, 250.0] {
            let fast = track.max_curvature_ahead(s, preview);
            let slow = scan(s, preview);
            // Equal magnitudes of opposite sign (a symmetric chicane) may come out either way.
            assert!((fast.abs() - slow.abs()).abs() < 1e-12, "s {s} preview {preview}: {fast} vs {slow}");
            let steps = (preview / 0.05).ceil() as usize;
            let attained = (0..=steps)
                .any(|k| track.sample(s + preview * k as f64 / steps.max(1) as f64).curvature == fast)
                || track.points().iter().any(|p| p.curvature == fast);
            assert!(attained, "s {s} preview {preview}: {fast}");
        }
    }
    // Around the whole loop it is the hairpin, and the preview is clamped.
    let hairpin = track.max_curvature_ahead(0.0, 1e9);
    assert!((hairpin - 1.0 / 12.0).abs() < 1e-9, "{hairpin}");
    assert_eq!(track.max_curvature_ahead(10.0, -5.0), track.sample(10.0).curvature);
    assert_eq!(track.max_curvature_ahead(10.0, f64::NAN), track.sample(10.0).curvature);
}

// ---------------------------------------------------------------- arc length, sampling, Frenet

#[test]
fn wrap_and_signed_gap_work_across_the_line() {
    let track = Track::builtin();
    let l = track.length();
    assert_eq!(track.wrap_s(0.0), 0.0);
    assert!((track.wrap_s(l + 3.0) - 3.0).abs() < 1e-9);
    assert!((track.wrap_s(-3.0) - (l - 3.0)).abs() < 1e-9);
    assert!(track.wrap_s(-1e-300) < l);
    assert!((track.signed_gap(l - 1.0, 1.0) - 2.0).abs() < 1e-9);
    assert!((track.signed_gap(1.0, l - 1.0) + 2.0).abs() < 1e-9);
    assert!((track.signed_gap(0.0, 0.5 * l) - 0.5 * l).abs() < 1e-9);
    assert!((track.signed_gap(0.5 * l, 0.0) - 0.5 * l).abs() < 1e-9);
    for k in 0..100 {
        let (a, b) = (k as f64 * 97.3 - 3000.0, k as f64 * -41.9 + 8000.0);
        let g = track.signed_gap(a, b);
        assert!(g > -0.5 * l && g <= 0.5 * l);
        assert!(track.signed_gap(track.wrap_s(a + g), b).abs() < 1e-6);
    }
    assert!(track.wrap_s(f64::NAN).is_nan());
}

#[test]
fn sample_interpolates_and_wraps() {
    let track = Track::builtin();
    for (k, p) in track.points().iter().enumerate().step_by(37) {
        let q = track.sample(k as f64 * track.ds());
        assert!((q.x - p.x).abs() < 1e-9 && (q.y - p.y).abs() < 1e-9);
        assert!(wrap_angle(q.heading - p.heading).abs() < 1e-9);
        assert_eq!(q.curvature, p.curvature);
        let r = track.sample(k as f64 * track.ds() + 3.0 * track.length());
        assert!((r.x - p.x).abs() < 1e-6 && (r.y - p.y).abs() < 1e-6);
    }
    let p = track.sample(f64::NAN);
    assert!(p.x.is_nan());
    let end = track.sample(track.length() - 1e-12);
    assert!((end.x - track.points()[0].x).abs() < 1e-6);
}

fn assert_round_trip(track: &Track) {
    let n = track.points().len();
    let mut worst: f64 = 0.0;
    for k in 0..2000 {
        let s = (k as f64 * 7.919) % track.length();
        let p = track.sample(s);
        let frac = ((k * 37) % 19) as f64 / 9.0 - 1.0; // -1 ..= 1
        let d = frac * if frac > 0.0 { p.width_left } else { p.width_right };
        let (x, y, heading) = track.to_world(s, d);
        assert!(wrap_angle(heading - p.heading).abs() < 1e-9);
        let hint = (s / track.ds()) as usize;
        for f in [
            track.project(x, y, None),
            track.project(x, y, Some(hint)),
            track.project(x, y, Some((hint + 25) % n)),
            // Stale hints: half a lap away, out of range.
            track.project(x, y, Some((hint + n / 2) % n)),
            track.project(x, y, Some(n + 5)),
        ] {
            let ds = track.signed_gap(s, f.s).abs();
            worst = worst.max(ds).max((f.d - d).abs());
            assert!(ds < 1e-6 && (f.d - d).abs() < 1e-6, "{}: s {s} d {d} -> {f:?}", track.name());
            assert!(f.index < n && track.signed_gap(track.points()[f.index].s, f.s) >= -1e-9);
            assert!(track.signed_gap(track.points()[f.index].s, f.s) <= track.ds() + 1e-9);
        }
    }
    assert!(worst < 1e-6);
}

#[test]
fn projection_inverts_to_world() {
    assert_round_trip(&Track::builtin());
    assert_round_trip(&macau());
    let monza = Track::from_tumftm_csv("Monza", &read_shared("tumftm/tracks/Monza.csv")).expect("Monza");
    assert_round_trip(&monza);
}

#[test]
fn projection_finds_the_nearest_line_far_off_and_fails_safe() {
    let track = Track::builtin();
    // 40 m outside the main straight: d is the true distance, whatever the hint.
    let (x, y, _) = track.to_world(700.0, -40.0);
    for hint in [None, Some(700), Some(3000)] {
        let f = track.project(x, y, hint);
        assert!((f.s - 700.0).abs() < 1e-6 && (f.d + 40.0).abs() < 1e-6, "{f:?}");
    }
    let f = track.project(f64::NAN, 0.0, Some(12));
    assert_eq!((f.d, f.index), (f64::INFINITY, 12));
    let f = track.project(0.0, f64::INFINITY, None);
    assert_eq!(f.d, f64::INFINITY);
}

#[test]
fn hinted_projection_follows_a_car_around_the_lap() {
    let track = macau();
    let mut at = track.project(track.points()[0].x, track.points()[0].y, None);
    let mut travelled = 0.0;
    let step = 0.37;
    let steps = (track.length() / step) as usize;
    for k in 1..=steps {
        let s = k as f64 * step;
        let d = 3.0 * (s / 40.0).sin();
        let (x, y, _) = track.to_world(s, d);
        let next = track.project(x, y, Some(at.index));
        travelled += track.signed_gap(at.s, next.s);
        at = next;
        assert!((at.d - d).abs() < 1e-6, "s {s}: {at:?}");
    }
    assert!((travelled - steps as f64 * step).abs() < 1e-6);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn project_round_trips_anywhere_on_the_road(s in 0.0f64..5431.0, frac in -1.0f64..1.0) {
        let track = builtin_cached();
        let p = track.sample(s);
        let d = frac * if frac > 0.0 { p.width_left } else { p.width_right };
        let (x, y, _) = track.to_world(s, d);
        let f = track.project(x, y, Some(((s / track.ds()) as usize + 40) % track.points().len()));
        prop_assert!(track.signed_gap(s, f.s).abs() < 1e-6);
        prop_assert!((f.d - d).abs() < 1e-6);
    }
}

/// A circle of `n` points of radius 100 m as each loader's format writes it.
fn circle_samples(n: usize) -> [String; 3] {
    let points: Vec<(f64, f64, f64)> = (0..n)
        .map(|k| {
            let a = k as f64 * std::f64::consts::TAU / n as f64;
            (100.0 * a.cos(), 100.0 * a.sin(), a + std::f64::consts::FRAC_PI_2)
        })
        .collect();
    let tum = points.iter().map(|(x, y, _)| format!("{x:.3},{y:.3},5.0,5.5\n")).collect::<String>();
    let line = points.iter().map(|(x, y, _)| format!("{x:.3},{y:.3}\n")).collect::<String>();
    let xyyaw = points.iter().map(|(x, y, yaw)| format!("{x:.3} {y:.3} {yaw:.4}\n")).collect::<String>();
    [format!("# x_m,y_m,w_tr_right_m,w_tr_left_m\n{tum}"), format!("# x_m,y_m\n{line}"), xyyaw]
}

proptest! {
    /// Each loader on mutations of valid files of every format: a track or an error, never a panic.
    #[test]
    fn mutated_tracks_never_panic(text in lap_proto::fuzz::mutated_text(&circle_samples(24).each_ref().map(String::as_str))) {
        let _ = Track::from_tumftm_csv("fuzz", &text);
        let _ = Track::from_raceline_csv("fuzz", &text, 10.0);
        let _ = Track::from_xyyaw_txt("fuzz", &text, 10.0);
    }

    #[test]
    fn loaders_never_panic(text in "[0-9eE.,#+\\- \\n\\r\\tnaNinf]{0,400}") {
        let _ = Track::from_tumftm_csv("fuzz", &text);
        let _ = Track::from_raceline_csv("fuzz", &text, 10.0);
        let _ = Track::from_xyyaw_txt("fuzz", &text, 10.0);
    }

    #[test]
    fn loaders_never_panic_on_random_points(pts in prop::collection::vec((-200.0f64..200.0, -200.0f64..200.0), 0..30)) {
        let text: String = pts.iter().map(|(x, y)| format!("{x},{y}\n")).collect();
        if let Ok(track) = Track::from_raceline_csv("fuzz", &text, 8.0) {
            prop_assert!(track.points().iter().all(|p| p.x.is_finite() && p.curvature.is_finite()));
            let _ = track.project(0.0, 0.0, Some(3));
            let _ = track.max_curvature_ahead(1.0, 100.0);
        }
    }
}

fn builtin_cached() -> &'static Track {
    static TRACK: std::sync::OnceLock<Track> = std::sync::OnceLock::new();
    TRACK.get_or_init(Track::builtin)
}

// ---------------------------------------------------------------- loaders

#[test]
fn loads_every_shared_format() {
    let m = macau();
    assert_eq!(m.name(), "macau_guia_ref_path");
    let tum = Track::load(&shared("tumftm/tracks/Monza.csv"), 99.0).expect("tumftm track");
    assert_eq!(tum.name(), "Monza");
    // Its own widths, not the argument.
    let p = tum.points()[0];
    assert!((p.width_right - 5.739).abs() < 0.05 && (p.width_left - 5.932).abs() < 0.05, "{p:?}");
    let line = Track::load(&shared("tumftm/racelines/Monza.csv"), 10.0).expect("race line");
    assert!(line.points().iter().all(|p| p.width_left == 5.0 && p.width_right == 5.0));
    for name in ["Budapest", "Monza", "Norisring", "Silverstone", "Spa"] {
        for dir in ["tracks", "racelines"] {
            let t = Track::load(&shared(&format!("tumftm/{dir}/{name}.csv")), 10.0).expect("loads");
            // Closed on a uniform grid: the last point joins the first with an ordinary step.
            let (a, b) = (t.points()[t.points().len() - 1], t.points()[0]);
            assert!(((b.x - a.x).hypot(b.y - a.y) - t.ds()).abs() < 0.01, "{name} {dir}");
            assert!((t.ds() - TRACK_DS).abs() < 1e-3);
            assert_no_self_intersection(&t, 50.0, 15.0);
        }
    }
}

#[test]
fn macau_is_closed_without_doubling_back() {
    let m = macau();
    // 5703.8 m of path minus its 59 m overlap with its own start, plus the closing step.
    assert!((m.length() - 5647.0).abs() < 5.0, "length {}", m.length());
    let pts = m.points();
    for (k, p) in pts.iter().enumerate() {
        let q = pts[(k + 1) % pts.len()];
        assert!(wrap_angle(q.heading - p.heading).abs() < 0.25, "heading jump at s = {}", p.s);
        assert!(((q.x - p.x).hypot(q.y - p.y) - m.ds()).abs() < 0.05 * m.ds(), "gap at s = {}", p.s);
    }
    // Driven in file order: the first kept row is on the start straight, heading -y.
    assert!(wrap_angle(pts[0].heading + 0.5 * PI).abs() < 0.05);
    let tightest = 1.0 / pts.iter().map(|p| p.curvature.abs()).fold(0.0, f64::max);
    assert!((4.5..6.5).contains(&tightest), "tightest radius {tightest}");
    // Clockwise in this frame: one full right turn.
    let turn: f64 = pts.iter().map(|p| p.curvature * m.ds()).sum();
    assert!((turn + TAU).abs() < 0.05, "turn {turn}");
    // The Melco hairpin's legs are 15 m apart: the 10 m roads do not touch.
    assert_no_self_intersection(&m, 50.0, 10.0);
}

#[test]
fn formats_parse_comments_blank_lines_and_crlf() {
    let tum = "\u{feff}# x_m,y_m,w_tr_right_m,w_tr_left_m\r\n\r\n 0, 0, 4, 5 \r\n100,0,4,5\r\n# mid comment\n100,100,4,5\n0,100,4,5\n";
    let t = Track::from_tumftm_csv("square", tum).expect("tum square");
    assert!(t.points().iter().all(|p| (p.width_left - 5.0).abs() < 1e-9 && (p.width_right - 4.0).abs() < 1e-9));
    let line = Track::from_raceline_csv("square", "0,0\n100,0\n100,100\n0,100\n", 6.0).expect("line square");
    assert!((line.points()[0].width_left - 3.0).abs() < 1e-12);
    let txt =
        Track::from_xyyaw_txt("square", "0 0 0\n100\t0 1.57\n  100 100 3.14\n0 100 -1.57\n", 6.0).expect("txt square");
    assert!((txt.length() - line.length()).abs() < 1e-9);
}

#[test]
fn duplicates_are_dropped() {
    let plain = circle_csv(50.0, 40);
    let mut doubled = String::new();
    for (k, l) in plain.lines().enumerate() {
        doubled.push_str(l);
        doubled.push('\n');
        if k % 3 == 1 {
            doubled.push_str(l);
            doubled.push('\n');
        }
    }
    // And a closing row equal to the first.
    doubled.push_str("50,0\n");
    let a = Track::from_raceline_csv("a", &plain, 8.0).expect("plain");
    let b = Track::from_raceline_csv("b", &doubled, 8.0).expect("with duplicates");
    assert_eq!(a.points().len(), b.points().len());
    for (p, q) in a.points().iter().zip(b.points()) {
        assert!((p.x - q.x).abs() < 1e-9 && (p.y - q.y).abs() < 1e-9);
    }
    // The Macau file starts with two identical rows.
    let text = read_shared("macau_guia_ref_path.txt");
    let mut rows = text.lines();
    assert_eq!(rows.next(), rows.next());
}

fn parse_line(err: TrackError) -> usize {
    match err {
        TrackError::Parse { line, .. } => line,
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn parse_errors_name_the_line() {
    let good = "# x_m,y_m,w_tr_right_m,w_tr_left_m\n0,0,4,4\n100,0,4,4\n100,100,4,4\n";
    let err = Track::from_tumftm_csv("bad", &format!("{good}0,100,4\n")).expect_err("3 columns");
    assert_eq!(
        err.to_string(),
        "line 5: expected 4 comma-separated numbers (x_m,y_m,w_tr_right_m,w_tr_left_m), found 3"
    );
    assert_eq!(parse_line(err), 5);
    let err = Track::from_tumftm_csv("bad", &format!("{good}0,1oo,4,4\n")).expect_err("not a number");
    assert_eq!(err.to_string(), "line 5: y_m: '1oo' is not a number");
    let err = Track::from_raceline_csv("bad", "0,0\n\n1,2,3\n", 10.0).expect_err("3 columns");
    assert_eq!(parse_line(err), 3);
    let err = Track::from_xyyaw_txt("bad", "0 0 0\n1 2\n", 10.0).expect_err("2 columns");
    assert_eq!(err.to_string(), "line 2: expected 3 whitespace-separated numbers (x,y,yaw), found 2");
    let err = Track::from_raceline_csv("bad", "0,0\n1,\n", 10.0).expect_err("empty field");
    assert_eq!(parse_line(err), 2);
}

fn degenerate(err: TrackError) -> String {
    match err {
        TrackError::Degenerate { message } => message,
        other => panic!("expected a degenerate-track error, got {other:?}"),
    }
}

#[test]
fn bad_values_are_degenerate_with_the_line() {
    let good = "0,0,4,4\n100,0,4,4\n100,100,4,4\n";
    let msg = degenerate(Track::from_tumftm_csv("bad", &format!("{good}0,NaN,4,4\n")).expect_err("NaN"));
    assert!(msg.contains("line 4") && msg.contains("y_m"), "{msg}");
    let msg = degenerate(Track::from_tumftm_csv("bad", &format!("#\n{good}0,100,-1,4\n")).expect_err("negative"));
    assert!(msg.contains("line 5") && msg.contains("negative") && msg.contains("w_tr_right_m"), "{msg}");
    let msg = degenerate(Track::from_xyyaw_txt("bad", "0 0 0\n1 0 inf\n", 10.0).expect_err("inf"));
    assert!(msg.contains("line 2") && msg.contains("yaw"), "{msg}");
    let msg = degenerate(Track::from_raceline_csv("bad", "0,0\n100,0\n100,100\n0,100\n", 0.0).expect_err("width"));
    assert!(msg.contains("width"), "{msg}");
    assert!(matches!(Track::from_raceline_csv("bad", "0,0\n1,0\n", f64::NAN), Err(TrackError::Degenerate { .. })));
    // A loop far too small to resample.
    let tiny = "0,0\n0.001,0\n0.001,0.001\n0,0.001\n";
    let msg = degenerate(Track::from_raceline_csv("tiny", tiny, 1.0).expect_err("tiny"));
    assert!(msg.contains("length"), "{msg}");
    // Coordinates in the wrong unit.
    let huge = "0,0\n1e9,0\n1e9,1e9\n0,1e9\n";
    assert!(matches!(Track::from_raceline_csv("huge", huge, 1.0), Err(TrackError::Degenerate { .. })));
    // Direct waypoints are checked too.
    let w = |x, y, wl| Waypoint { x, y, width_left: wl, width_right: 1.0 };
    let msg = degenerate(
        Track::from_waypoints("w", &[w(0.0, 0.0, 1.0), w(50.0, 0.0, -2.0), w(50.0, 50.0, 1.0), w(0.0, 50.0, 1.0)])
            .expect_err("negative"),
    );
    assert!(msg.contains("waypoint 1"), "{msg}");
}

#[test]
fn empty_and_tiny_files_have_too_few_points() {
    for text in ["", "# only a comment\n", "\n\n"] {
        let err = Track::from_tumftm_csv("empty", text).expect_err("empty");
        assert!(matches!(err, TrackError::TooFewPoints { found: 0, min: 4 }), "{err:?}");
    }
    let err = Track::from_raceline_csv("three", "0,0\n10,0\n10,10\n10,10\n", 5.0).expect_err("three");
    assert!(matches!(err, TrackError::TooFewPoints { found: 3, min: 4 }), "{err:?}");
    assert_eq!(err.to_string(), "too few distinct points for a closed track: found 3, need at least 4");
}

#[test]
fn load_reports_io_and_format_errors() {
    let missing = Path::new("/nonexistent/dir/track.csv");
    let err = Track::load(missing, 10.0).expect_err("missing");
    assert!(matches!(&err, TrackError::Io { path, .. } if path == missing), "{err:?}");
    assert!(err.to_string().contains("/nonexistent/dir/track.csv"));
    assert!(std::error::Error::source(&err).is_some());
    let err = Track::load(Path::new("/tmp/track.json"), 10.0).expect_err("extension");
    assert!(matches!(err, TrackError::Io { .. }), "{err:?}");

    let dir = std::env::temp_dir().join(format!("lap-track-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).expect("write temp file");
        p
    };
    let three = write("three.csv", "# x,y,z\n1,2,3\n4,5,6\n");
    assert_eq!(parse_line(Track::load(&three, 10.0).expect_err("3 columns")), 2);
    let empty = write("empty.csv", "# nothing\n");
    assert!(matches!(Track::load(&empty, 10.0), Err(TrackError::TooFewPoints { found: 0, .. })));
    let square = write("Square.CSV", "0,0\n100,0\n100,100\n0,100\n");
    assert_eq!(Track::load(&square, 10.0).expect("2-column csv").name(), "Square");
    let txt = write("path.txt", "0 0 0\n100 0 0\n100 100 0\n0 100 0\n");
    assert_eq!(Track::load(&txt, 10.0).expect("txt").name(), "path");
    std::fs::remove_dir_all(&dir).ok();
}
