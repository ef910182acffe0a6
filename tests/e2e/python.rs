//! The Python environment of the tests that check us against outside tools (cvxpy): a virtual environment
//! under `target/lap-python`, made on first use from `tests/python/requirements.txt` (PyPI), or the
//! interpreter `LAP_PYTHON` names.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The workspace's root.
pub fn workspace() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// The interpreter with the test requirements installed; panics with what failed.
pub fn python() -> &'static Path {
    static PYTHON: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let made = PYTHON.get_or_init(|| {
        if let Ok(python) = std::env::var("LAP_PYTHON") {
            return Ok(PathBuf::from(python));
        }
        let venv = workspace().join("target/lap-python");
        let python = venv.join("bin/python");
        let requirements = workspace().join("tests/python/requirements.txt");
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
        Err(e) => panic!("the tests' Python environment could not be made: {e}"),
    }
}

fn run(command: &mut Command) -> Result<(), String> {
    let out = command.output().map_err(|e| format!("{command:?}: {e}"))?;
    if out.status.success() { Ok(()) } else { Err(format!("{command:?}: {}", String::from_utf8_lossy(&out.stderr))) }
}
