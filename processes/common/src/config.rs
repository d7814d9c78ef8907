//! Loading a process's configuration in three layers: the defaults, overridden by the
//! TOML file of `--config` (if any), overridden by the process's own flags; then
//! validated.
//!
//! The configuration types are `serde::Deserialize + Default` with
//! `#[serde(deny_unknown_fields, default)]`: a key missing from the file keeps its
//! default, an unknown key is refused. Every error names the file, and where it can the
//! key (`bounds.pour_x`), so a typo is found without reading the schema.
//!
//! Every [`ConfigError`] makes the process exit with [`EXIT_BAD_USAGE`](crate::EXIT_BAD_USAGE)
//! (see [`exit_code`](crate::exit_code)).

use serde::Serialize;
use serde::de::DeserializeOwned;
use std::fmt::Display;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// Why a configuration could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("reading config file {}: {error}", .path.display())]
    Read {
        /// The config file.
        path: PathBuf,
        /// Why reading failed (in the message, so not repeated as its cause).
        error: std::io::Error,
    },
    /// The file is not TOML of the configuration's schema (syntax, an unknown key, a
    /// value of the wrong type).
    #[error("config file {}{}: {error}", .path.display(), key_part(.key.as_deref()))]
    Parse {
        /// The config file.
        path: PathBuf,
        /// The dotted key the error is at (`bounds.pour_x`), when it is at one.
        key: Option<String>,
        /// The TOML error, with its line, column and what was expected.
        error: Box<toml::de::Error>,
    },
    /// The values, file and flags applied, do not pass the configuration's checks.
    #[error("{}{message}", file_part(.path.as_deref()))]
    Invalid {
        /// The config file, if one was read.
        path: Option<PathBuf>,
        /// What the check said (it names the key).
        message: String,
    },
}

fn key_part(key: Option<&str>) -> String {
    key.map(|k| format!(", key `{k}`")).unwrap_or_default()
}

fn file_part(path: Option<&Path>) -> String {
    path.map(|p| format!("config file {}: ", p.display()))
        .unwrap_or_else(|| "config: ".into())
}

impl ConfigError {
    /// A failed check of the loaded values; `path` is the file read, if any. The
    /// message is `error` with its causes (`{:#}`).
    pub fn invalid(path: Option<&Path>, error: impl Display) -> Self {
        Self::Invalid {
            path: path.map(Path::to_path_buf),
            message: format!("{error:#}"),
        }
    }

    /// The dotted key the error is at, when known.
    pub fn key(&self) -> Option<&str> {
        match self {
            Self::Parse { key, .. } => key.as_deref(),
            _ => None,
        }
    }

    /// The config file the error is about, if any.
    pub fn path(&self) -> Option<&Path> {
        match self {
            Self::Read { path, .. } | Self::Parse { path, .. } => Some(path),
            Self::Invalid { path, .. } => path.as_deref(),
        }
    }
}

/// Defaults ← `file` ← `flags`, then `validate`. `flags` sets the keys the command line
/// overrides; `validate` checks the result (its error becomes
/// [`ConfigError::Invalid`]).
///
/// ```
/// # use serde::Deserialize;
/// #[derive(Debug, Default, Deserialize)]
/// #[serde(deny_unknown_fields, default)]
/// struct Config { seed: u64 }
///
/// let flag_seed = Some(7);
/// let c: Config = tasklevel_process::config::load(
///     None,
///     |c: &mut Config| if let Some(s) = flag_seed { c.seed = s },
///     |_| Ok::<_, String>(()),
/// )?;
/// assert_eq!(c.seed, 7);
/// # Ok::<_, tasklevel_process::config::ConfigError>(())
/// ```
pub fn load<C, E>(
    file: Option<&Path>,
    flags: impl FnOnce(&mut C),
    validate: impl FnOnce(&C) -> Result<(), E>,
) -> Result<C, ConfigError>
where
    C: DeserializeOwned + Default,
    E: Display,
{
    let mut config = match file {
        Some(path) => from_file(path)?,
        None => C::default(),
    };
    flags(&mut config);
    validate(&config).map_err(|e| ConfigError::invalid(file, e))?;
    Ok(config)
}

/// A process's configuration: a TOML table whose missing keys take their defaults, with
/// checks of the values. Loading, parsing and printing are the same for every process;
/// each says only how its values are checked.
pub trait ProcessConfig: DeserializeOwned + Serialize + Default {
    /// What a failed check says (it names the key).
    type Invalid: Display;

    /// Checks the values.
    fn validate(&self) -> Result<(), Self::Invalid>;

    /// Reads `path` (keys it lacks take their defaults) and validates.
    fn load(path: &Path) -> Result<Self, ConfigError> {
        load(Some(path), |_: &mut Self| {}, Self::validate)
    }

    /// Parses TOML `text` and validates; `origin` (a file name, "launch file [learner]")
    /// names it in errors.
    fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let origin = Path::new(origin);
        let config: Self = from_toml(text, origin)?;
        config
            .validate()
            .map_err(|e| ConfigError::invalid(Some(origin), e))?;
        Ok(config)
    }

    /// Every key as TOML (what `--print-config` prints; [`parse`](Self::parse) reads it
    /// back to the same values).
    fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# cannot serialise config: {e}\n"))
    }
}

/// Reads and parses `path` (keys it lacks take their defaults); does not validate.
pub fn from_file<C: DeserializeOwned>(path: &Path) -> Result<C, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|error| ConfigError::Read {
        path: path.to_path_buf(),
        error,
    })?;
    from_toml(&text, path)
}

/// Parses `text`; `path` names it in errors. Does not validate.
pub fn from_toml<C: DeserializeOwned>(text: &str, path: &Path) -> Result<C, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse {
        path: path.to_path_buf(),
        key: e.span().and_then(|s| key_at(text, &s)),
        error: Box::new(e),
    })
}

/// The dotted path of the innermost key whose name or value covers `span`'s start.
fn key_at(text: &str, span: &Range<usize>) -> Option<String> {
    let doc = toml::de::DeTable::parse(text).ok()?;
    let mut best: Option<(usize, String)> = None;
    visit(doc.get_ref(), "", span.start, &mut best);
    best.map(|(_, key)| key)
}

/// Records in `best` the entry with the narrowest span around `at` (its key's span or
/// its value's).
fn visit(
    table: &toml::de::DeTable<'_>,
    prefix: &str,
    at: usize,
    best: &mut Option<(usize, String)>,
) {
    for (key, value) in table.iter() {
        let path = if prefix.is_empty() {
            key.get_ref().to_string()
        } else {
            format!("{prefix}.{}", key.get_ref())
        };
        for span in [key.span(), value.span()] {
            if span.contains(&at) && best.as_ref().is_none_or(|(w, _)| span.len() < *w) {
                *best = Some((span.len(), path.clone()));
            }
        }
        match value.get_ref() {
            toml::de::DeValue::Table(t) => visit(t, &path, at, best),
            toml::de::DeValue::Array(a) => {
                for (i, item) in a.iter().enumerate() {
                    if let toml::de::DeValue::Table(t) = item.get_ref() {
                        visit(t, &format!("{path}[{i}]"), at, best);
                    }
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Clone, PartialEq, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    struct Inner {
        lo: f64,
        hi: f64,
    }

    impl Default for Inner {
        fn default() -> Self {
            Self { lo: 0.0, hi: 1.0 }
        }
    }

    #[derive(Debug, Clone, PartialEq, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    struct Conf {
        seed: u64,
        name: String,
        range: Inner,
    }

    impl Default for Conf {
        fn default() -> Self {
            Self {
                seed: 1,
                name: "default".into(),
                range: Inner::default(),
            }
        }
    }

    fn ok(_: &Conf) -> Result<(), String> {
        Ok(())
    }

    fn temp_file(tag: &str, text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("tl-process-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("conf.toml");
        std::fs::write(&path, text).expect("write");
        path
    }

    #[test]
    fn defaults_then_file_then_flags() {
        let none: Conf = load(None, |_| {}, ok).expect("defaults");
        assert_eq!(none, Conf::default());

        let file = temp_file("layers", "seed = 5\nname = \"file\"\n[range]\nhi = 2.0\n");
        let from_file: Conf = load(Some(&file), |_| {}, ok).expect("file");
        assert_eq!(
            from_file,
            Conf {
                seed: 5,
                name: "file".into(),
                range: Inner { lo: 0.0, hi: 2.0 },
            },
            "the file's keys over the defaults, the others kept"
        );
        let flagged: Conf = load(Some(&file), |c: &mut Conf| c.seed = 9, ok).expect("flags");
        assert_eq!(flagged.seed, 9, "a flag over the file");
        assert_eq!(
            flagged.name, "file",
            "keys without a flag keep the file's value"
        );
        let _ = std::fs::remove_file(&file);
    }

    #[test]
    fn an_unknown_key_is_named_with_its_file() {
        let file = temp_file("unknown", "seed = 5\n[range]\nhigh = 2.0\n");
        let e = load::<Conf, String>(Some(&file), |_| {}, ok).expect_err("unknown key");
        assert!(matches!(e, ConfigError::Parse { .. }), "{e:?}");
        assert_eq!(e.key(), Some("range.high"));
        assert_eq!(e.path(), Some(file.as_path()));
        let text = e.to_string();
        assert!(
            text.contains(&file.display().to_string()) && text.contains("key `range.high`"),
            "{text}"
        );
        assert!(text.contains("unknown field"), "{text}");

        let e = from_toml::<Conf>("sede = 5\n", Path::new("x.toml")).expect_err("top level");
        assert_eq!(e.key(), Some("sede"));
        let _ = std::fs::remove_file(&file);
    }

    #[test]
    fn a_wrong_type_is_named_by_key() {
        let e = from_toml::<Conf>("seed = 1\n[range]\nlo = \"low\"\n", Path::new("x.toml"))
            .expect_err("wrong type");
        assert_eq!(e.key(), Some("range.lo"), "{e}");
        let e = from_toml::<Conf>("seed = = 1\n", Path::new("x.toml")).expect_err("syntax");
        assert!(e.to_string().starts_with("config file x.toml"), "{e}");
    }

    #[test]
    fn a_missing_file_and_a_failed_check_name_the_file() {
        let missing = Path::new("/nonexistent/tasklevel.toml");
        let e = load::<Conf, String>(Some(missing), |_| {}, ok).expect_err("missing");
        assert!(matches!(e, ConfigError::Read { .. }), "{e:?}");
        assert!(e.to_string().contains("/nonexistent/tasklevel.toml"), "{e}");

        let file = temp_file("invalid", "seed = 0\n");
        let e = load(
            Some(&file),
            |_| {},
            |c: &Conf| {
                if c.seed == 0 {
                    Err("seed must be at least 1")
                } else {
                    Ok(())
                }
            },
        )
        .expect_err("invalid");
        assert!(matches!(e, ConfigError::Invalid { .. }), "{e:?}");
        assert_eq!(
            e.to_string(),
            format!("config file {}: seed must be at least 1", file.display())
        );
        // A flag can repair what the file set: only the result is checked.
        let c = load(
            Some(&file),
            |c: &mut Conf| c.seed = 3,
            |c: &Conf| {
                if c.seed == 0 { Err("seed") } else { Ok(()) }
            },
        )
        .expect("repaired by a flag");
        assert_eq!(c.seed, 3);
        let _ = std::fs::remove_file(&file);
    }
}
