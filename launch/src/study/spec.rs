//! The study file: parsing, merging each config onto the base launch file, and checking
//! every resulting launch file before any run starts.
//!
//! ```toml
//! [study]
//! name = "baseline"          # report directory prefix (default: the file name without .toml)
//! description = "..."        # free text, copied into the report (default "")
//! base = "../default.toml"   # launch file the configs modify, relative to the study file
//!                            # (default "../default.toml")
//! seeds = [1, 2, 3, 4, 5]    # one run per config and seed (default [1, 2, 3])
//! episodes = 60              # episodes per run (default: the base file's [run] episodes)
//! last = 20                  # the "last" metrics average over the last N episodes (default 20)
//! parallel = 2               # runs at a time (default 2)
//! out_dir = "studies"        # where report directories go, relative to the current
//!                            # directory (default "studies")
//!
//! [simulator]                # optional: keys merged into every config's [simulator]
//! particles = 100            # (likewise [run], [learner], [planner], [bridge])
//!
//! [[config]]                 # at least one
//! name = "nn"                # required, unique; letters, digits, '-', '_', '.'
//! description = "..."        # free text (default "")
//! run = { model = "nn" }     # keys of the launch file's [run] table
//! [config.planner]           # keys merged into the launch file's [planner] table
//! kappa = 0.0                # (likewise simulator, learner, bridge)
//! ```
//!
//! Tables merge key by key (nested tables recursively), the config's keys over the
//! study-wide ones over the base file's. `seed` and `episodes` belong to `[study]`.

use crate::config::{KNOWN_PROCESSES, LaunchFile, absolutize_paths};
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Tables a study file (and each config) may set: `[run]` and one per process.
pub fn override_tables() -> Vec<&'static str> {
    let mut t = vec!["run"];
    t.extend(KNOWN_PROCESSES);
    t
}

/// The `[study]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StudySettings {
    /// Report directory prefix and run-name prefix (default: the file name without .toml).
    pub name: String,
    /// Free text shown in the report (default "").
    pub description: String,
    /// Launch file the configs modify, relative to the study file (default
    /// "../default.toml").
    pub base: PathBuf,
    /// Seeds every config runs with (default [1, 2, 3]).
    pub seeds: Vec<u64>,
    /// Episodes per run (default: the base file's `[run] episodes`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub episodes: Option<u64>,
    /// The "last" metrics average over the last `last` episodes of a run (default 20;
    /// fewer if the run is shorter).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last: Option<usize>,
    /// Runs at a time (default 2).
    pub parallel: usize,
    /// Where report directories go (default "studies").
    pub out_dir: PathBuf,
}

impl Default for StudySettings {
    fn default() -> Self {
        Self {
            name: String::new(),
            description: String::new(),
            base: "../default.toml".into(),
            seeds: vec![1, 2, 3],
            episodes: None,
            last: None,
            parallel: 2,
            out_dir: "studies".into(),
        }
    }
}

/// Keys to merge into the launch file, by table (`run`, `simulator`, …).
pub type Overrides = BTreeMap<String, toml::Table>;

/// One `[[config]]` entry as written.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigSpec {
    /// Unique name; its runs are `<name>-seed<seed>`.
    pub name: String,
    /// Free text shown in the report.
    pub description: String,
    /// The config's tables, merged over the study-wide ones.
    pub overrides: Overrides,
}

/// One config, resolved: its launch file, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedConfig {
    /// The config as written.
    pub spec: ConfigSpec,
    /// The merged launch file as TOML (what each of its runs is started with).
    pub launch_text: String,
    /// The same, parsed and checked.
    pub launch: LaunchFile,
}

/// A parsed, resolved and checked study.
#[derive(Debug, Clone, PartialEq)]
pub struct Study {
    /// The study file it came from.
    pub file: PathBuf,
    /// Settings with every default and command-line override applied; `base` is
    /// absolute and `episodes` is set.
    pub settings: StudySettings,
    /// The study-wide tables (`[run]`, `[simulator]`, … outside `[[config]]`).
    pub common: Overrides,
    /// Every config, resolved, in file order.
    pub configs: Vec<ResolvedConfig>,
}

/// Command-line values that override `[study]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SettingsOverride {
    /// `--seeds`.
    pub seeds: Option<Vec<u64>>,
    /// `--episodes`.
    pub episodes: Option<u64>,
    /// `--parallel`.
    pub parallel: Option<usize>,
}

/// Merges `src` into `dst`: tables recursively, any other value replaces.
pub fn merge(dst: &mut toml::Table, src: &toml::Table) {
    for (k, v) in src {
        match (dst.get_mut(k), v) {
            (Some(toml::Value::Table(d)), toml::Value::Table(s)) => merge(d, s),
            _ => {
                dst.insert(k.clone(), v.clone());
            }
        }
    }
}

/// Takes the override tables out of `table`; `what` names the place in errors.
fn take_overrides(table: &mut toml::Table, what: &str) -> Result<Overrides> {
    let mut out = Overrides::new();
    for name in override_tables() {
        match table.remove(name) {
            None => {}
            Some(toml::Value::Table(t)) => {
                if let Some(key) = ["seed", "episodes"]
                    .into_iter()
                    .find(|k| name == "run" && t.contains_key(*k))
                {
                    bail!("{what}: set {key} in [study] (seeds, episodes), not in [run]");
                }
                out.insert(name.to_string(), t);
            }
            Some(_) => bail!("{what}: {name} must be a table"),
        }
    }
    Ok(out)
}

fn config_spec(value: toml::Value, index: usize, origin: &str) -> Result<ConfigSpec> {
    let toml::Value::Table(mut t) = value else {
        bail!("{origin}: [[config]] #{} is not a table", index + 1);
    };
    let name = match t.remove("name") {
        Some(toml::Value::String(s)) => s,
        Some(_) => bail!("{origin}: [[config]] #{}: name must be a string", index + 1),
        None => bail!("{origin}: [[config]] #{} has no name", index + 1),
    };
    let what = format!("{origin}, config \"{name}\"");
    if !crate::config::is_plain_name(&name) {
        bail!("{what}: name must be letters, digits, '-', '_' or '.' (it names run directories)");
    }
    let description = match t.remove("description") {
        Some(toml::Value::String(s)) => s,
        None => String::new(),
        Some(_) => bail!("{what}: description must be a string"),
    };
    let overrides = take_overrides(&mut t, &what)?;
    if let Some(key) = t.keys().next() {
        bail!(
            "{what}: unknown key {key:?} (known: name, description, {})",
            override_tables().join(", ")
        );
    }
    Ok(ConfigSpec {
        name,
        description,
        overrides,
    })
}

impl Study {
    /// Reads, resolves and checks the study file at `path`.
    pub fn load(path: &Path, over: &SettingsOverride) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading study file {}", path.display()))?;
        Self::parse(&text, path, over)
    }

    /// Parses `text` (the file at `path`: names it in errors, and relative paths are
    /// relative to its directory), applies `over`, and checks every config.
    pub fn parse(text: &str, path: &Path, over: &SettingsOverride) -> Result<Self> {
        let origin = path.display().to_string();
        let mut table: toml::Table =
            toml::from_str(text).with_context(|| format!("{origin}: not valid TOML"))?;
        let mut settings: StudySettings = match table.remove("study") {
            Some(v) => v
                .try_into()
                .with_context(|| format!("{origin}: in [study]"))?,
            None => StudySettings::default(),
        };
        let configs = match table.remove("config") {
            Some(toml::Value::Array(a)) => a,
            Some(_) => bail!("{origin}: config must be an array of tables ([[config]])"),
            None => bail!("{origin}: no [[config]]: a study needs at least one"),
        };
        let common = take_overrides(&mut table, &origin)?;
        if let Some(key) = table.keys().next() {
            bail!(
                "{origin}: unknown table or key {key:?} (known: [study], [[config]], {})",
                override_tables()
                    .iter()
                    .map(|t| format!("[{t}]"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        let dir = path.parent().unwrap_or(Path::new("."));
        let mut common = common;
        let mut specs = configs
            .into_iter()
            .enumerate()
            .map(|(i, v)| config_spec(v, i, &origin))
            .collect::<Result<Vec<_>>>()?;
        // Paths a study file sets are relative to it, the base's to the base.
        for o in std::iter::once(&mut common).chain(specs.iter_mut().map(|s| &mut s.overrides)) {
            for (process, table) in o.iter_mut() {
                absolutize_paths(process, table, dir).with_context(|| origin.clone())?;
            }
        }
        let mut names = BTreeSet::new();
        for s in &specs {
            if !names.insert(s.name.as_str()) {
                bail!("{origin}: config name \"{}\" is used twice", s.name);
            }
        }

        if settings.name.is_empty() {
            settings.name = path
                .file_stem()
                .map_or("study".into(), |s| s.to_string_lossy().into_owned());
        }
        if let Some(v) = &over.seeds {
            settings.seeds = v.clone();
        }
        if let Some(v) = over.episodes {
            settings.episodes = Some(v);
        }
        if let Some(v) = over.parallel {
            settings.parallel = v;
        }
        check_settings(&settings, &origin)?;

        let base_path = dir.join(&settings.base);
        let base_text = std::fs::read_to_string(&base_path).with_context(|| {
            format!(
                "{origin}: [study] base: reading launch file {}",
                base_path.display()
            )
        })?;
        let base_origin = base_path.display().to_string();
        let base = LaunchFile::parse(&base_text, &base_origin)?;
        settings.base = base_path
            .canonicalize()
            .with_context(|| format!("{}", base_path.display()))?;
        let episodes = *settings.episodes.get_or_insert(base.run.episodes);
        let mut base_table: toml::Table =
            toml::from_str(&base_text).with_context(|| format!("{base_origin}: not valid TOML"))?;
        let base_dir = base_path.parent().unwrap_or(Path::new("."));
        for (process, value) in base_table.iter_mut() {
            if let toml::Value::Table(t) = value {
                absolutize_paths(process, t, base_dir).with_context(|| base_origin.clone())?;
            }
        }

        let configs = specs
            .into_iter()
            .map(|spec| {
                let what = format!("{origin}, config \"{}\" (on base {base_origin})", spec.name);
                resolve(&base_table, &common, spec, &settings.name, episodes, &what)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            file: path.to_path_buf(),
            settings,
            common,
            configs,
        })
    }

    /// Runs in the study: (config index, seed), configs outer.
    pub fn runs(&self) -> Vec<(usize, u64)> {
        (0..self.configs.len())
            .flat_map(|c| self.settings.seeds.iter().map(move |&s| (c, s)))
            .collect()
    }

    /// Episodes per run.
    pub fn episodes(&self) -> u64 {
        self.settings.episodes.unwrap_or(1)
    }

    /// Episodes at the end of each run that the "last" metrics average over.
    pub fn last(&self) -> usize {
        self.settings
            .last
            .unwrap_or(super::metrics::LAST)
            .min(self.episodes() as usize)
    }

    /// The resolved study as TOML: settings after overrides, absolute base, and the
    /// configs as written (the report's `study.toml`; it can be run again as it is).
    pub fn to_toml(&self) -> Result<String> {
        let part = |key: &str, v: toml::Value| -> Result<String> {
            let mut t = toml::Table::new();
            t.insert(key.to_string(), v);
            Ok(toml::to_string_pretty(&t)?)
        };
        let mut parts = vec![part("study", toml::Value::try_from(&self.settings)?)?];
        for (name, t) in &self.common {
            parts.push(part(name, toml::Value::Table(t.clone()))?);
        }
        for c in &self.configs {
            let mut t = toml::Table::new();
            t.insert("name".into(), c.spec.name.clone().into());
            if !c.spec.description.is_empty() {
                t.insert("description".into(), c.spec.description.clone().into());
            }
            for (name, o) in &c.spec.overrides {
                t.insert(name.clone(), toml::Value::Table(o.clone()));
            }
            parts.push(part("config", toml::Value::Array(vec![t.into()]))?);
        }
        Ok(parts.join("\n"))
    }
}

fn check_settings(s: &StudySettings, origin: &str) -> Result<()> {
    if s.seeds.is_empty() {
        bail!("{origin}: [study] seeds is empty");
    }
    let mut seen = BTreeSet::new();
    if let Some(dup) = s.seeds.iter().find(|&&x| !seen.insert(x)) {
        bail!("{origin}: [study] seeds lists {dup} twice");
    }
    if s.episodes == Some(0) {
        bail!("{origin}: [study] episodes must be at least 1");
    }
    if s.parallel == 0 {
        bail!("{origin}: [study] parallel must be at least 1");
    }
    if s.last == Some(0) {
        bail!("{origin}: [study] last must be at least 1");
    }
    if !crate::config::is_plain_name(&s.name) {
        bail!(
            "{origin}: [study] name {:?} must be letters, digits, '-', '_' or '.'",
            s.name
        );
    }
    Ok(())
}

/// The table `name` of `t`, created empty if missing.
fn table_mut<'a>(t: &'a mut toml::Table, name: &str, what: &str) -> Result<&'a mut toml::Table> {
    match t
        .entry(name)
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
    {
        toml::Value::Table(d) => Ok(d),
        _ => bail!("{what}: the base's {name} is not a table"),
    }
}

/// Merges the study-wide and the config's tables onto the base launch file, and checks
/// the result as a launch file and each process table with the process's own rules.
fn resolve(
    base: &toml::Table,
    common: &Overrides,
    spec: ConfigSpec,
    study: &str,
    episodes: u64,
    what: &str,
) -> Result<ResolvedConfig> {
    let mut merged = base.clone();
    for o in [common, &spec.overrides] {
        for (name, t) in o {
            merge(table_mut(&mut merged, name, what)?, t);
        }
    }
    let run = table_mut(&mut merged, "run", what)?;
    run.insert("name".into(), format!("{study}-{}", spec.name).into());
    run.insert("episodes".into(), toml::Value::Integer(episodes as i64));
    let launch_text = toml::to_string_pretty(&merged).with_context(|| what.to_string())?;
    let launch = LaunchFile::parse(&launch_text, what)?;
    launch.check_process_tables()?;
    Ok(ResolvedConfig {
        spec,
        launch_text,
        launch,
    })
}
