//! Config fixtures of every process (`launch/tests/configs/<process>/`): each
//! `valid-*.toml` passes that process's own rules, each `invalid-*.toml` is refused with
//! an error containing the text of its first line (`# error: <text>`).

use std::path::{Path, PathBuf};
use tasklevel_launch::config::{KNOWN_PROCESSES, check_process_config};

fn fixtures(process: &str, prefix: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/configs")
        .join(process);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| Some(e.ok()?.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(prefix) && n.ends_with(".toml"))
        })
        .collect();
    files.sort();
    files
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn every_process_has_valid_and_invalid_fixtures() {
    for process in KNOWN_PROCESSES {
        assert!(
            !fixtures(process, "valid-").is_empty(),
            "{process}: no valid fixture"
        );
        assert!(
            !fixtures(process, "invalid-").is_empty(),
            "{process}: no invalid fixture"
        );
    }
}

#[test]
fn valid_fixtures_pass_their_process_rules() {
    for process in KNOWN_PROCESSES {
        for f in fixtures(process, "valid-") {
            let origin = f.display().to_string();
            if let Err(e) = check_process_config(process, &read(&f), &origin) {
                panic!("{origin}: {e:#}");
            }
        }
    }
}

#[test]
fn invalid_fixtures_are_refused_naming_the_culprit() {
    for process in KNOWN_PROCESSES {
        for f in fixtures(process, "invalid-") {
            let text = read(&f);
            let origin = f.display().to_string();
            let needle = text
                .lines()
                .next()
                .and_then(|l| l.strip_prefix("# error: "))
                .unwrap_or_else(|| panic!("{origin}: first line must be `# error: <text>`"));
            let err = match check_process_config(process, &text, &origin) {
                Ok(()) => panic!("{origin}: accepted"),
                Err(e) => format!("{e:#}"),
            };
            assert!(
                err.contains(needle),
                "{origin}: {err:?} does not name {needle:?}"
            );
        }
    }
}
