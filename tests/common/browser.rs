//! Headless Chromium for the tests that read the operator's page
//! (tests/web.rs, tests/page.rs, tests/warnings.rs).

use std::process::{Command, Output};

/// `chromium` on the PATH, or `None` outside CI (CI must have it).
pub fn chromium() -> Option<&'static str> {
    for name in ["chromium", "chromium-browser"] {
        if Command::new(name)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success())
        {
            return Some(name);
        }
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "CI is set but chromium is not installed (.ci/run installs it)"
    );
    eprintln!("skipped: no chromium on this machine (apt-get install chromium)");
    None
}

/// Headless Chromium at `url` with its own profile (`profile` names it
/// within this process), eight seconds of virtual time for the page's
/// scripts, `env` in its environment and `args` after the common flags.
pub fn headless(
    browser: &str,
    profile: &str,
    env: &[(&str, &str)],
    args: &[&str],
    url: &str,
) -> Output {
    let dir = std::env::temp_dir().join(format!(
        "freeformd-chromium-{profile}-{}",
        std::process::id()
    ));
    Command::new(browser)
        .envs(env.iter().copied())
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
        ])
        .arg(format!("--user-data-dir={}", dir.display()))
        .arg("--virtual-time-budget=8000")
        .args(args)
        .arg(url)
        .output()
        .unwrap()
}

/// The DOM [`headless`] Chromium renders at `url`.
pub fn dom(browser: &str, profile: &str, env: &[(&str, &str)], args: &[&str], url: &str) -> String {
    let mut all = args.to_vec();
    all.push("--dump-dom");
    let o = headless(browser, profile, env, &all, url);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}
