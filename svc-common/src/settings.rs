//! How a LAP process joins Zenoh (settings, flags, a private endpoint for links inside one process), its
//! command line, settings files, and the errors of settings that cannot work.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// What a process is on Zenoh.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    Peer,
    Client,
    Router,
}

/// `value` as one of `T`'s values (a setting from the environment), or a message naming them.
pub fn one_of<T: clap::ValueEnum>(value: &str) -> Result<T, String> {
    T::from_str(value, false).map_err(|_| {
        let names: Vec<String> =
            T::value_variants().iter().filter_map(|v| Some(v.to_possible_value()?.get_name().to_string())).collect();
        format!("must be one of {}, got {value:?}", names.join(", "))
    })
}

/// How a process joins Zenoh.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohArgs {
    /// A Zenoh config file (JSON5) to start from.
    pub config_file: Option<PathBuf>,
    pub mode: ZenohMode,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7447`.
    pub connect: Vec<String>,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// Multicast scouting (off: peers find each other only through `connect`).
    pub multicast: bool,
}

impl Default for ZenohArgs {
    fn default() -> Self {
        Self { config_file: None, mode: ZenohMode::Peer, connect: Vec::new(), listen: Vec::new(), multicast: false }
    }
}

impl ZenohArgs {
    /// The Zenoh config these arguments describe.
    pub fn to_config(&self) -> Result<zenoh::Config, ConfigError> {
        let zenoh = |e: Box<dyn std::error::Error + Send + Sync>| ConfigError::Zenoh(e.to_string());
        let mut config = match &self.config_file {
            Some(path) => zenoh::Config::from_file(path).map_err(zenoh)?,
            None => zenoh::Config::default(),
        };
        config.insert_json5("mode", &json(&self.mode)).map_err(zenoh)?;
        config.insert_json5("scouting/multicast/enabled", &json(&self.multicast)).map_err(zenoh)?;
        if !self.connect.is_empty() {
            config.insert_json5("connect/endpoints", &json(&self.connect)).map_err(zenoh)?;
        }
        if !self.listen.is_empty() {
            config.insert_json5("listen/endpoints", &json(&self.listen)).map_err(zenoh)?;
        }
        Ok(config)
    }

    /// Applies `LAP_ZENOH_MODE`, `_CONNECT`, `_LISTEN` (comma-separated), `_CONFIG` and `_MULTICAST`;
    /// other names are left alone.
    pub fn apply_env(&mut self, name: &str, value: &str) -> Result<(), ConfigError> {
        let list = |v: &str| v.split(',').filter(|s| !s.is_empty()).map(str::to_string).collect();
        match name {
            "LAP_ZENOH_MODE" => self.mode = one_of(value).map_err(|e| ConfigError::Env(name.into(), e))?,
            "LAP_ZENOH_CONNECT" => self.connect = list(value),
            "LAP_ZENOH_LISTEN" => self.listen = list(value),
            "LAP_ZENOH_CONFIG" => self.config_file = Some(value.into()),
            "LAP_ZENOH_MULTICAST" => {
                self.multicast =
                    value.parse().map_err(|e: std::str::ParseBoolError| ConfigError::Env(name.into(), e.to_string()))?
            }
            _ => {}
        }
        Ok(())
    }
}

/// A Zenoh endpoint on a Unix socket that no other process uses: a fresh path in a folder of this
/// process's own under the temporary folder (`name` says whose it is). Links inside one process (the
/// simulator's live modes, the benches, the tests) listen here instead of on a TCP port, so two runs on one
/// machine never contend for a port and none is picked before it is known to be free.
pub fn private_endpoint(name: &str) -> std::io::Result<String> {
    use std::os::unix::fs::DirBuilderExt;
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let dir = std::env::temp_dir().join(format!("lap-{}", std::process::id()));
    std::fs::DirBuilder::new().recursive(true).mode(0o700).create(&dir)?;
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let path = dir.join(format!("{name}-{n}.sock"));
    // The kernel's limit on a socket's path (`sun_path`, 108 bytes with its terminating zero).
    if path.as_os_str().len() >= 108 {
        return Err(std::io::Error::other(format!(
            "the socket path {} is longer than a Unix socket allows; set TMPDIR to a shorter folder",
            path.display()
        )));
    }
    Ok(format!("unixsock-stream/{}", path.display()))
}

/// The command line every LAP service takes: its settings file, `--check`, and the Zenoh flags.
#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct ServiceArgs {
    /// A JSON config file (every field optional; `LAP_*` environment variables override it).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Load and check the configuration, print it, and exit.
    #[arg(long)]
    pub check: bool,
    #[command(flatten)]
    pub zenoh: ZenohFlags,
}

/// The Zenoh flags every LAP service takes; each one given overrides the settings' value (after the file
/// and the environment).
#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct ZenohFlags {
    /// A Zenoh config file (JSON5) to start from.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub config_file: Option<PathBuf>,
    #[arg(long = "zenoh-mode", value_name = "MODE", value_enum)]
    pub mode: Option<ZenohMode>,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7447` (comma-separated or repeated).
    #[arg(long = "zenoh-connect", value_name = "ENDPOINT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// Endpoints to listen on (comma-separated or repeated).
    #[arg(long = "zenoh-listen", value_name = "ENDPOINT", value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Multicast scouting: `true` or `false`.
    #[arg(long = "zenoh-multicast", value_name = "BOOL")]
    pub multicast: Option<bool>,
}

impl ZenohFlags {
    /// `args` with every flag given in place of its value.
    pub fn apply(&self, args: &mut ZenohArgs) {
        if let Some(file) = &self.config_file {
            args.config_file = Some(file.clone());
        }
        if let Some(mode) = self.mode {
            args.mode = mode;
        }
        if !self.connect.is_empty() {
            args.connect = self.connect.clone();
        }
        if !self.listen.is_empty() {
            args.listen = self.listen.clone();
        }
        if let Some(multicast) = self.multicast {
            args.multicast = multicast;
        }
    }
}

/// The settings in `file` (JSON, every field optional), or the defaults without one.
pub fn read_json<T: serde::de::DeserializeOwned + Default>(file: Option<&Path>) -> Result<T, ConfigError> {
    let Some(path) = file else { return Ok(T::default()) };
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError::File(path.into(), e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| ConfigError::File(path.into(), e.to_string()))
}

/// JSON text of a value, for Zenoh's `insert_json5` (strings, booleans and lists of strings always encode).
fn json<T: Serialize>(value: &T) -> String {
    serde_json::to_string(value).unwrap_or_default()
}

/// A setting that cannot work, or a file that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{0}: {1}")]
    Invalid(&'static str, String),
    #[error("reading {0}: {1}")]
    File(PathBuf, String),
    #[error("environment variable {0}: {1}")]
    Env(String, String),
    #[error("zenoh config: {0}")]
    Zenoh(String),
}
