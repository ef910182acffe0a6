//! The planning step allocates nothing after warm-up (ARCHITECTURE.md invariant 2), proved by counting
//! every allocation the test's thread makes while it steps the planner.

#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Arc;

use lap_planner::clock::monotonic_ns;
use lap_planner::fd::FdConfig;
use lap_planner::plan::Decision;
use lap_planner::planner::Planner;
use lap_planner::reference::speed_envelope;
use lap_planner::sa::SaConfig;
use lap_planner::track::Track;
use lap_planner::vehicle::VehicleParams;
use lap_proto::{EgoState, Footprint, Mode, Obstacle, Pose2, SpeedCommand, Vec2};

/// The system allocator, counting this thread's allocations (tests run on threads of their own).
struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded unchanged to the system allocator; the counter is a thread-local Cell
// with a const initialiser, which itself never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|n| n.set(n.get() + 1));
        // SAFETY: same contract as ours.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as ours.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|n| n.set(n.get() + 1));
        // SAFETY: same contract as ours.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

/// What 1,000 steps did.
struct Steps {
    allocations: u64,
    feasible: usize,
    most_obstacles: usize,
    in_mode: usize,
    sa_solves: u64,
}

/// Steps the planner under decisions for `mode` 1,000 times after a warm-up.
fn thousand_steps(mode: Mode) -> Steps {
    let track = Arc::new(Track::builtin());
    let car = VehicleParams::metagrandprix();
    let speed = Arc::new(speed_envelope(&track, &car));
    let mut planner = Planner::new(track.clone(), speed, car, FdConfig::default(), SaConfig::default(), monotonic_ns)
        .expect("valid settings");
    // Forty cars on both sides, more than FD keeps (so its replacement of the farthest runs too), all
    // moving; the ego drives its own plan forward, everything in steps of the plan's 0.1 s.
    const { assert!(40 > lap_planner::forecast::MAX_OBSTACLES) };
    let mut obstacles: Vec<Obstacle> = (0..40)
        .map(|k| {
            let (x, y, yaw) = track.to_world(20.0 + 3.0 * k as f64, if k % 2 == 0 { -3.5 } else { 3.5 });
            Obstacle {
                id: k,
                stamp_ns: 0,
                pose: Pose2 { x, y, yaw },
                velocity: Vec2 { x: 20.0 * yaw.cos(), y: 20.0 * yaw.sin() },
                footprint: Footprint::Box { length: 4.69, width: 1.85 },
            }
        })
        .collect();
    let (x, y, yaw) = track.to_world(0.0, 0.0);
    let mut ego =
        EgoState { stamp_ns: 0, pose: Pose2 { x, y, yaw }, speed: 25.0, yaw_rate: 0.0, accel: 0.0, steer_angle: 0.0 };
    let decisions = [SpeedCommand::Keep, SpeedCommand::Acc, SpeedCommand::Dec];
    let mut step = |i: u64, ego: &mut EgoState, obstacles: &mut [Obstacle]| {
        let decision = Decision { mode, speed: decisions[(i % 3) as usize] };
        let plan = planner.step(i * 100_000_000, ego, obstacles, decision);
        let next = plan.trajectory.points[1];
        (ego.pose.x, ego.pose.y, ego.pose.yaw, ego.speed) = (next.x, next.y, next.yaw, next.v);
        ego.stamp_ns = (i + 1) * 100_000_000;
        for o in obstacles.iter_mut() {
            o.pose.x += o.velocity.x * 0.1;
            o.pose.y += o.velocity.y * 0.1;
        }
        let stats = &plan.stats;
        (usize::from(stats.feasible), stats.obstacles, usize::from(stats.mode == mode), stats.iterations as u64)
    };
    for i in 0..20 {
        step(i, &mut ego, &mut obstacles);
    }
    let before = allocations();
    let mut steps = Steps { allocations: 0, feasible: 0, most_obstacles: 0, in_mode: 0, sa_solves: 0 };
    for i in 20..1020 {
        let (ok, seen, same, solves) = step(i, &mut ego, &mut obstacles);
        steps.feasible += ok;
        steps.most_obstacles = steps.most_obstacles.max(seen);
        steps.in_mode += same;
        steps.sa_solves += solves;
    }
    steps.allocations = allocations() - before;
    steps
}

#[test]
fn fd_step_allocates_nothing_over_a_thousand_steps() {
    let Steps { allocations: during, feasible, most_obstacles: most, .. } = thousand_steps(Mode::Fd);
    assert!(feasible > 500, "the loop should mostly plan, not brake: {feasible} of 1000 feasible");
    assert_eq!(most, lap_planner::forecast::MAX_OBSTACLES, "the nearest-obstacles replacement ran");
    assert_eq!(during, 0, "{during} allocations in 1000 planning steps");
    // The counter works: an allocation is seen.
    let probe = allocations();
    drop(std::hint::black_box(vec![1u8; 64]));
    assert!(allocations() > probe);
}

/// SA's own code allocates nothing either; Clarabel makes one allocation per solve (its timers rebuild a
/// nested map), so the count must be exactly the number of primal solves.
#[test]
fn sa_step_allocates_only_inside_the_solver() {
    let steps = thousand_steps(Mode::Sa);
    assert!(steps.in_mode > 900 && steps.feasible > 500, "{} in SA, {} feasible", steps.in_mode, steps.feasible);
    assert!(steps.sa_solves >= steps.in_mode as u64, "{} solves in {} SA steps", steps.sa_solves, steps.in_mode);
    assert_eq!(steps.allocations, steps.sa_solves, "allocations vs primal solves in 1000 steps");
}
