//! systemd credentials for the secret files of the configuration.
//!
//! Under a unit with `LoadCredential=mqtt.pass:/etc/freeformd/secrets/...`
//! systemd copies the secret into a private directory and names it in
//! `$CREDENTIALS_DIRECTORY` (`/run/credentials/<unit>/`). That directory
//! differs per instance, so one configuration cannot spell it; instead a
//! relative secret path (`password_file = "mqtt.pass"`) is a credential
//! name there, and an absolute path under any `/run/credentials/<unit>/` is
//! taken from this process's own directory. Without the variable (a shell,
//! another service manager) relative paths are taken from the config
//! file's directory as every other path.

use std::path::{Component, Path, PathBuf};

/// The variable systemd sets when the unit has credentials.
pub const CREDENTIALS_VAR: &str = "CREDENTIALS_DIRECTORY";

/// Where systemd puts every unit's credentials directory.
const CREDENTIALS_ROOT: &str = "/run/credentials";

/// This process's credentials directory, if systemd gave it one.
pub fn directory() -> Option<PathBuf> {
    std::env::var_os(CREDENTIALS_VAR)
        .map(PathBuf::from)
        .filter(|p| p.is_absolute())
}

/// Where a secret file named `p` in the configuration is read from.
pub(crate) fn resolve(p: &Path, base: &Path, credentials: Option<&Path>) -> PathBuf {
    match credentials {
        Some(dir) if p.is_relative() => super::lexically_normal(&dir.join(p)),
        Some(dir) => match under_credentials_root(p) {
            Some(name) => dir.join(name),
            None => p.to_path_buf(),
        },
        None if p.is_relative() => super::lexically_normal(&base.join(p)),
        None => p.to_path_buf(),
    }
}

/// `NAME` of `/run/credentials/<unit>/NAME` (NAME may hold directories).
fn under_credentials_root(p: &Path) -> Option<PathBuf> {
    let rest = p.strip_prefix(CREDENTIALS_ROOT).ok()?;
    let mut parts = rest.components();
    match parts.next() {
        Some(Component::Normal(_)) => {}
        _ => return None,
    }
    let name: PathBuf = parts.collect();
    let plain = name.components().all(|c| matches!(c, Component::Normal(_)));
    (plain && !name.as_os_str().is_empty()).then_some(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = "/etc/freeformd";
    const CREDS: &str = "/run/credentials/freeformd@cmm-02.service";

    fn at(p: &str, creds: Option<&str>) -> PathBuf {
        resolve(Path::new(p), Path::new(BASE), creds.map(Path::new))
    }

    #[test]
    fn a_relative_secret_is_a_credential_name_under_systemd() {
        assert_eq!(
            at("mqtt.pass", Some(CREDS)),
            Path::new(CREDS).join("mqtt.pass")
        );
        assert_eq!(
            at("./tls/key.pem", Some(CREDS)),
            Path::new(CREDS).join("tls/key.pem")
        );
    }

    #[test]
    fn another_instances_credentials_path_is_taken_from_this_ones() {
        let other = "/run/credentials/freeformd@cmm-01.service/mqtt.pass";
        assert_eq!(at(other, Some(CREDS)), Path::new(CREDS).join("mqtt.pass"));
    }

    #[test]
    fn other_absolute_paths_stay_as_written() {
        assert_eq!(
            at("/etc/ssl/ca.pem", Some(CREDS)),
            Path::new("/etc/ssl/ca.pem")
        );
        assert_eq!(
            at("/run/credentials/x/../../etc/shadow", Some(CREDS)),
            Path::new("/run/credentials/x/../../etc/shadow")
        );
        assert_eq!(
            at("/run/credentials/only-a-unit", Some(CREDS)),
            Path::new("/run/credentials/only-a-unit")
        );
    }

    #[test]
    fn without_credentials_a_relative_secret_is_beside_the_config_file() {
        assert_eq!(
            at("secrets/mqtt.pass", None),
            Path::new("/etc/freeformd/secrets/mqtt.pass")
        );
        let run = "/run/credentials/freeformd@cmm-01.service/mqtt.pass";
        assert_eq!(at(run, None), Path::new(run));
    }
}
