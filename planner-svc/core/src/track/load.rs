//! Track file loaders: TUMFTM track and race-line CSVs and `x y yaw` text paths.
//!
//! These run once, before planning starts, on files a person picked; a bad file must say which line
//! is wrong and why, never panic. Every format is read as a closed loop (the last row connects to the
//! first) and goes through [`Track::from_waypoints`], so all tracks share one smoothing pipeline.

use std::path::{Path, PathBuf};

use super::Track;
use super::spline::{Waypoint, validate};

/// Why a track could not be built.
#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    /// The file could not be read (missing, unreadable, not UTF-8, or an unknown extension).
    #[error("cannot read track file {}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A line of the file is malformed.
    #[error("line {line}: {message}")]
    Parse {
        /// 1-based line number in the file.
        line: usize,
        /// What is wrong with it.
        message: String,
    },
    /// Fewer distinct points than a loop needs (after dropping duplicates).
    #[error("too few distinct points for a closed track: found {found}, need at least {min}")]
    TooFewPoints {
        /// Distinct points found.
        found: usize,
        /// Points needed.
        min: usize,
    },
    /// Values that parse but cannot make a track: non-finite, negative widths, zero length.
    #[error("degenerate track: {message}")]
    Degenerate {
        /// What is wrong, naming the line where there is one.
        message: String,
    },
}

/// How the fields of a row are separated.
#[derive(Debug, Clone, Copy)]
enum Sep {
    Comma,
    Whitespace,
}

/// The numeric rows of `text` with their 1-based line numbers: blank lines and lines starting with
/// '#' are skipped; every other line must hold exactly `cols.len()` numbers (named by `cols`).
fn parse_rows(text: &str, sep: Sep, cols: &[&str]) -> Result<Vec<(usize, Vec<f64>)>, TrackError> {
    let mut rows = Vec::new();
    for (k, raw) in text.lines().enumerate() {
        let line = k + 1;
        let content = raw.trim_start_matches('\u{feff}').trim();
        if content.is_empty() || content.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = match sep {
            Sep::Comma => content.split(',').map(str::trim).collect(),
            Sep::Whitespace => content.split_whitespace().collect(),
        };
        if fields.len() != cols.len() {
            let kind = match sep {
                Sep::Comma => "comma-separated",
                Sep::Whitespace => "whitespace-separated",
            };
            return Err(TrackError::Parse {
                line,
                message: format!("expected {} {kind} numbers ({}), found {}", cols.len(), cols.join(","), fields.len()),
            });
        }
        let mut values = Vec::with_capacity(cols.len());
        for (field, col) in fields.iter().zip(cols) {
            let value: f64 = field
                .parse()
                .map_err(|_| TrackError::Parse { line, message: format!("{col}: '{field}' is not a number") })?;
            if !value.is_finite() {
                return Err(TrackError::Degenerate {
                    message: format!("line {line}: {col} is {value}, not a finite number"),
                });
            }
            values.push(value);
        }
        rows.push((line, values));
    }
    Ok(rows)
}

/// Checks a user-given total width, m.
fn check_width(width: f64) -> Result<f64, TrackError> {
    if width.is_finite() && width > 0.0 {
        Ok(width)
    } else {
        Err(TrackError::Degenerate { message: format!("track width must be a positive number of metres, got {width}") })
    }
}

/// Builds the track, naming the file line of a waypoint in any validation error.
fn build(name: &str, rows: &[(usize, Vec<f64>)], waypoints: Vec<Waypoint>) -> Result<Track, TrackError> {
    validate(&waypoints, |i| format!("line {}", rows.get(i).map_or(0, |r| r.0)))?;
    Track::from_waypoints(name, &waypoints)
}

impl Track {
    /// A TUMFTM racetrack-database centre line: rows `x_m,y_m,w_tr_right_m,w_tr_left_m` (metres),
    /// '#' comment lines, a closed loop.
    pub fn from_tumftm_csv(name: &str, text: &str) -> Result<Track, TrackError> {
        let rows = parse_rows(text, Sep::Comma, &["x_m", "y_m", "w_tr_right_m", "w_tr_left_m"])?;
        for (line, r) in &rows {
            for (value, col) in [(r[2], "w_tr_right_m"), (r[3], "w_tr_left_m")] {
                if value < 0.0 {
                    return Err(TrackError::Degenerate {
                        message: format!("line {line}: negative width {col} = {value} m"),
                    });
                }
            }
        }
        let waypoints =
            rows.iter().map(|(_, r)| Waypoint { x: r[0], y: r[1], width_left: r[3], width_right: r[2] }).collect();
        build(name, &rows, waypoints)
    }

    /// A race line without widths: rows `x_m,y_m`, '#' comment lines, a closed loop; the road is
    /// `width` metres wide, split evenly either side of the line.
    pub fn from_raceline_csv(name: &str, text: &str, width: f64) -> Result<Track, TrackError> {
        let half = 0.5 * check_width(width)?;
        let rows = parse_rows(text, Sep::Comma, &["x_m", "y_m"])?;
        let waypoints =
            rows.iter().map(|(_, r)| Waypoint { x: r[0], y: r[1], width_left: half, width_right: half }).collect();
        build(name, &rows, waypoints)
    }

    /// A path of whitespace-separated `x y yaw` rows (metres, radians), driven in file order, as an
    /// open recording that is closed here (a recording that runs past its start is trimmed, see
    /// [`Track::from_waypoints`]); the road is `width` metres wide, split evenly. The yaw column is
    /// checked but not used: heading comes from the fitted line, which is consistent with the
    /// positions by construction.
    pub fn from_xyyaw_txt(name: &str, text: &str, width: f64) -> Result<Track, TrackError> {
        let half = 0.5 * check_width(width)?;
        let rows = parse_rows(text, Sep::Whitespace, &["x", "y", "yaw"])?;
        let waypoints =
            rows.iter().map(|(_, r)| Waypoint { x: r[0], y: r[1], width_left: half, width_right: half }).collect();
        build(name, &rows, waypoints)
    }

    /// Reads a track file and picks the format from it: `.txt` is `x y yaw`
    /// ([`Track::from_xyyaw_txt`]); `.csv` with 4 columns is a TUMFTM track (its own widths, `width`
    /// unused), with 2 columns a race line ([`Track::from_raceline_csv`]). The name is the file stem.
    pub fn load(path: &Path, width: f64) -> Result<Track, TrackError> {
        let io = |source| TrackError::Io { path: path.to_path_buf(), source };
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        if !matches!(ext.as_deref(), Some("txt" | "csv")) {
            return Err(io(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "unknown track file extension (expected .txt for x y yaw, or .csv)",
            )));
        }
        let text = std::fs::read_to_string(path).map_err(io)?;
        let name = path.file_stem().map_or_else(|| "track".to_string(), |s| s.to_string_lossy().into_owned());
        if ext.as_deref() == Some("txt") {
            return Track::from_xyyaw_txt(&name, &text, width);
        }
        let first = text.lines().enumerate().find(|(_, l)| {
            let l = l.trim_start_matches('\u{feff}').trim();
            !l.is_empty() && !l.starts_with('#')
        });
        match first.map(|(k, l)| (k + 1, l.split(',').count())) {
            None => Err(TrackError::TooFewPoints { found: 0, min: super::spline::MIN_WAYPOINTS }),
            Some((_, 4)) => Track::from_tumftm_csv(&name, &text),
            Some((_, 2)) => Track::from_raceline_csv(&name, &text, width),
            Some((line, found)) => Err(TrackError::Parse {
                line,
                message: format!(
                    "expected 4 (x_m,y_m,w_tr_right_m,w_tr_left_m) or 2 (x_m,y_m) comma-separated numbers, found {found}"
                ),
            }),
        }
    }
}
