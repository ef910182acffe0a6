//! CommonRoad: plan through the benchmark's scenarios and write solutions its official checker judges.
//!
//! [`scenario`] reads the XML (no Python at run time), [`road`] turns the lanelet network into the
//! planner's road, [`ks`] is the checker's vehicle model that the ego drives as, and [`solve`] runs the
//! planner in closed loop and writes the solution file; [`bench`] runs a folder of scenarios and has the
//! official checker (PyPI `commonroad-drivability-checker`, in a Python the user names) judge them.

pub mod bench;
pub mod ks;
pub mod road;
pub mod scenario;
pub mod solve;

pub use scenario::{Scenario, ScenarioError};
pub use solve::{CommonRoadConfig, CommonRoadPlanner, Outcome, SolveError, solution_xml, solve};
