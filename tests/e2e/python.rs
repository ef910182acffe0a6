//! The Python environments of the tests that check us against outside tools: virtual environments under
//! `target/`, each made on first use from its requirements file in `tests/python/` (PyPI), or the
//! interpreter an environment variable names.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The workspace's root.
pub fn workspace() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// The interpreter with `requirements.txt` installed (cvxpy, rosbags, highway-env, eclipse-zenoh, ...), or
/// `LAP_PYTHON`; panics with what failed.
pub fn python() -> &'static Path {
    static PYTHON: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    environment(&PYTHON, "LAP_PYTHON", "lap-python", "requirements.txt")
}

/// The interpreter with CommonRoad's solution checker (`commonroad-requirements.txt`), or
/// `LAP_COMMONROAD_PYTHON`. Its own environment: its pins conflict with cvxpy's.
pub fn commonroad_python() -> &'static Path {
    static PYTHON: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    environment(&PYTHON, "LAP_COMMONROAD_PYTHON", "lap-commonroad", "commonroad-requirements.txt")
}

fn environment(
    cell: &'static OnceLock<Result<PathBuf, String>>,
    variable: &str,
    folder: &str,
    requirements: &str,
) -> &'static Path {
    let made = cell.get_or_init(|| {
        if let Ok(python) = std::env::var(variable) {
            return Ok(PathBuf::from(python));
        }
        let venv = workspace().join("target").join(folder);
        let python = venv.join("bin/python");
        let requirements = workspace().join("tests/python").join(requirements);
        let stamp = venv.join("requirements.txt");
        let wanted = std::fs::read_to_string(&requirements).map_err(|e| format!("{}: {e}", requirements.display()))?;
        if std::fs::read_to_string(&stamp).ok().as_deref() == Some(wanted.as_str()) {
            return Ok(python);
        }
        run(Command::new("python3").arg("-m").arg("venv").arg(&venv))?;
        run(Command::new(&python).args(["-m", "pip", "install", "-q", "-r"]).arg(&requirements))?;
        std::fs::write(&stamp, wanted).map_err(|e| e.to_string())?;
        Ok(python)
    });
    match made {
        Ok(python) => python,
        Err(e) => panic!("the tests' Python environment {folder} could not be made: {e}"),
    }
}

fn run(command: &mut Command) -> Result<(), String> {
    let out = command.output().map_err(|e| format!("{command:?}: {e}"))?;
    if out.status.success() { Ok(()) } else { Err(format!("{command:?}: {}", String::from_utf8_lossy(&out.stderr))) }
}
