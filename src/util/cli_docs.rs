//! Man pages and shell completions from a clap definition, so the
//! installed documentation is the command line itself: `freeformd
//! generate-man DIR` and `cmm-sim generate-man DIR` (hidden subcommands)
//! write them at package build time.

use clap_complete::Shell;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// The hidden subcommands both binaries take (flattened into their
/// command enums with `#[command(flatten)]`), so the package build calls
/// them the same way and they answer the same way.
#[derive(Clone, Debug, clap::Subcommand)]
pub enum DocsCommand {
    /// Write the man pages (NAME.8 for the daemon, NAME.1 for the
    /// simulator, NAME-SUBCOMMAND.1) into DIR; for packaging.
    #[command(hide = true)]
    GenerateMan {
        /// Created if missing.
        dir: PathBuf,
    },
    /// Write bash, zsh and fish completions under DIR (bash/NAME,
    /// zsh/_NAME, fish/NAME.fish); for packaging.
    #[command(hide = true)]
    GenerateCompletions {
        /// Created if missing.
        dir: PathBuf,
    },
}

impl DocsCommand {
    /// Writes the files for `cmd` (the binary's whole command line; its
    /// own page in man `section`: "8" for a daemon, "1" for a command) and
    /// names each on stdout: exit 0; or says on stderr why it could not,
    /// after the binary's name: exit 1.
    pub fn run(self, cmd: clap::Command, section: &str) -> ExitCode {
        let name = cmd.get_name().to_string();
        let written = match self {
            DocsCommand::GenerateMan { dir } => write_man_pages(cmd, &dir, section),
            DocsCommand::GenerateCompletions { dir } => write_completions(cmd, &dir),
        };
        match written {
            Ok(files) => {
                for f in files {
                    crate::outln!("{}", f.display());
                }
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("{name}: cannot write the files: {e}");
                ExitCode::FAILURE
            }
        }
    }
}

/// `NAME.SECTION` and one `NAME-SUB.1` per visible subcommand into `dir`
/// (created if missing); returns the man pages now in `dir`. The
/// subcommands are commands (section 1) whatever the main page's section.
pub(crate) fn write_man_pages(
    cmd: clap::Command,
    dir: &Path,
    section: &str,
) -> std::io::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)?;
    let name = cmd.get_name().to_string();
    let mut title = Vec::new();
    clap_mangen::Man::new(cmd.clone())
        .section(section)
        .render_title(&mut title)?;
    clap_mangen::generate_to(cmd, dir)?;
    if section != "1" {
        // clap writes NAME.1, whose SUBCOMMANDS name NAME-SUB(1) as they
        // are: only its title line (.TH) says the section.
        let one = dir.join(format!("{name}.1"));
        let page = retitled(&std::fs::read_to_string(&one)?, &title);
        std::fs::write(dir.join(format!("{name}.{section}")), page)?;
        std::fs::remove_file(&one)?;
    }
    pages_in(dir, section)
}

/// `page` with its `.TH` line replaced by the one in `title` (clap's
/// rendering of a title alone).
fn retitled(page: &str, title: &[u8]) -> String {
    let title = String::from_utf8_lossy(title);
    let th = title.lines().find(|l| l.starts_with(".TH "));
    page.lines()
        .map(|l| match (l.starts_with(".TH "), th) {
            (true, Some(th)) => th,
            _ => l,
        })
        .flat_map(|l| [l, "\n"])
        .collect()
}

fn pages_in(dir: &Path, section: &str) -> std::io::Result<Vec<PathBuf>> {
    let mut pages = Vec::new();
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.extension().is_some_and(|e| e == "1" || e == section) {
            pages.push(path);
        }
    }
    pages.sort();
    Ok(pages)
}

/// Where each shell looks for a completion file of `name`, relative to
/// the completions root: Debian's bash-completion, zsh and fish paths.
fn completion_path(shell: Shell, name: &str) -> PathBuf {
    match shell {
        Shell::Bash => PathBuf::from(format!("bash/{name}")),
        Shell::Zsh => PathBuf::from(format!("zsh/_{name}")),
        Shell::Fish => PathBuf::from(format!("fish/{name}.fish")),
        other => PathBuf::from(format!("{other}/{name}")),
    }
}

/// bash, zsh and fish completions of `cmd` under `dir/bash/NAME`,
/// `dir/zsh/_NAME` and `dir/fish/NAME.fish`; returns the files written.
pub(crate) fn write_completions(
    mut cmd: clap::Command,
    dir: &Path,
) -> std::io::Result<Vec<PathBuf>> {
    let name = cmd.get_name().to_string();
    cmd = visible(&cmd);
    let mut written = Vec::new();
    for shell in [Shell::Bash, Shell::Zsh, Shell::Fish] {
        let path = dir.join(completion_path(shell, &name));
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
        }
        let mut file = std::fs::File::create(&path)?;
        clap_complete::generate(shell, &mut cmd, &name, &mut file);
        written.push(path);
    }
    Ok(written)
}

/// `script` (clap's bash completion) with the value of every `option`
/// (`--cutoff`) completed from the words the shell function `function`
/// prints instead of as a file name, clap's completion of a free value;
/// and how many options it changed (0: clap's script has no such case).
pub fn bash_values_from(script: &str, option: &str, function: &str) -> (String, usize) {
    let case = format!("{option})");
    let file_names = "COMPREPLY=($(compgen -f \"${cur}\"))";
    let words = format!("COMPREPLY=($(compgen -W \"$({function})\" -- \"${{cur}}\"))");
    let mut out = String::with_capacity(script.len() + 256);
    let mut changed = 0;
    let mut in_case = false;
    for line in script.lines() {
        let indent = &line[..line.len() - line.trim_start().len()];
        if in_case && line.trim() == file_names {
            out.push_str(indent);
            out.push_str(&words);
            changed += 1;
        } else {
            out.push_str(line);
        }
        out.push('\n');
        in_case = line.trim() == case;
    }
    (out, changed)
}

/// `cmd` without its hidden subcommands and arguments (the packaging's
/// `generate-*`): what the completions offer. clap_complete offers hidden
/// subcommands too. The names are leaked (clap without its `string`
/// feature takes `'static` text): a few bytes, once, in a process that
/// writes the files and exits.
fn visible(cmd: &clap::Command) -> clap::Command {
    let mut out = clap::Command::new(cmd.get_name().to_string().leak() as &'static str);
    if let Some(v) = cmd.get_version() {
        out = out.version(v.to_string().leak() as &'static str);
    }
    out.args(cmd.get_arguments().filter(|a| !a.is_hide_set()).cloned())
        .subcommands(
            cmd.get_subcommands()
                .filter(|s| !s.is_hide_set())
                .map(visible),
        )
}
