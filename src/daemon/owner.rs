//! An administrator's shell is not the unit's user. The commands that
//! read an instance (`status`, `history`, `reindex`, `replay`, `trigger`,
//! `check-config`) run as root on a service's instance would leave files
//! the service cannot write (`history` creates `history.sqlite` and its
//! WAL): run as root, they run again as the owner of the instance's state
//! directory (the nearest existing one of its parents: the unit's
//! `StateDirectory`, or `/var/lib/freeformd`), with that user's group and
//! no supplementary groups, and exit with its status. A directory owned by
//! root stays root's; when the user cannot be taken, the command refuses
//! with a sentence naming the user and what to type.

use crate::config::Config;
use std::os::unix::fs::MetadataExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};

/// When this process is root and the instance of `config_path` belongs to
/// another user: the exit status of the same command run as that user
/// (or of the refusal). `None`: go on as this process (not root, the
/// instance is root's, or the configuration does not load, which the
/// command itself reports).
pub fn as_instance_owner(config_path: &Path) -> Option<ExitCode> {
    if !rustix::process::geteuid().is_root() {
        return None;
    }
    let cfg = Config::load_daemon(config_path).ok()?;
    let (dir, uid, gid) = owner(&cfg.state.dir.join(&cfg.instrument.name))?;
    if uid == 0 {
        return None;
    }
    let refuse = |why: String| {
        eprintln!(
            "freeformd: {} belongs to uid {uid}, and run as root this command would leave files \
             that user cannot write; {why}: run it as that user (sudo -u '#{uid}' freeformd …)",
            dir.display()
        );
        Some(ExitCode::from(2))
    };
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => return refuse(format!("this program cannot be found again ({e})")),
    };
    let status = Command::new(exe)
        .args(std::env::args_os().skip(1))
        .uid(uid)
        .gid(gid)
        .status();
    match status {
        Ok(s) => Some(match s.code() {
            Some(c) => ExitCode::from(u8::try_from(c).unwrap_or(1)),
            None => ExitCode::FAILURE,
        }),
        Err(e) => refuse(format!("it could not be run as that user ({e})")),
    }
}

/// The nearest existing directory of `dir` and its parents, with its
/// owner and group.
fn owner(dir: &Path) -> Option<(PathBuf, u32, u32)> {
    dir.ancestors().find_map(|d| {
        std::fs::symlink_metadata(d)
            .ok()
            .filter(|m| m.is_dir())
            .map(|m| (d.to_path_buf(), m.uid(), m.gid()))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_owner_is_that_of_the_nearest_existing_directory() {
        let tmp = std::env::temp_dir();
        let (dir, uid, _) = owner(&tmp.join("freeformd-no-such/state/cmm")).unwrap();
        assert_eq!(dir, tmp);
        assert_eq!(uid, std::fs::metadata(&tmp).unwrap().uid());
    }
}
