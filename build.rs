//! Makes `target/release/redm` run from a fresh shell with no environment variables:
//! rpaths for LibTorch (torch-sys only rpaths its own static lib) and for the libpython of the
//! interpreter named by PYO3_PYTHON (otherwise Debian's system libpython is picked up), and the
//! venv's site-packages baked in so the embedded interpreter finds gymnasium.
use std::process::Command;

fn main() {
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath={lib}");
        // libtorch_cuda is only reached through static initialisers; keep it linked when present.
        if std::path::Path::new(&lib).join("libtorch_cuda.so").exists() {
            println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
            println!("cargo:rustc-link-arg=-ltorch_cuda");
            println!("cargo:rustc-link-arg=-Wl,--as-needed");
        }
    }
    pyo3_build_config::add_libpython_rpath_link_args();

    let python = std::env::var("PYO3_PYTHON").unwrap_or_else(|_| "python3".into());
    let ask = |code: &str| {
        Command::new(&python)
            .args(["-c", code])
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .unwrap_or_default()
    };
    let site = ask("import sysconfig; print(sysconfig.get_paths()['purelib'])");
    // The embedded interpreter would otherwise derive its home from `python3` on PATH and may load
    // another installation's standard library (Debian's) into this libpython.
    let home = ask("import sys; print(sys.base_prefix)");
    println!("cargo:rustc-env=REDM_BUILD_SITE_PACKAGES={site}");
    println!("cargo:rustc-env=REDM_BUILD_PYTHON_HOME={home}");
    println!("cargo:rustc-env=REDM_BUILD_PYTHON={python}");

    // The commit the binary was built from, `-dirty` with uncommitted changes to tracked files,
    // for the provenance of runs (run.json, job.json, summaries); `unknown` outside a git checkout.
    // Watched: what is compiled in (src, the embedded configs and Python scripts) and the git
    // files a commit or checkout changes (only those that exist: a missing one would rerun this
    // script on every build).
    let git = |args: &[&str]| Command::new("git").args(args).output().ok().filter(|o| o.status.success()).map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    let mut watched: Vec<std::path::PathBuf> = ["src", "configs", "scripts", "Cargo.toml", "Cargo.lock", "build.rs"].iter().map(Into::into).collect();
    for dir in [git(&["rev-parse", "--git-dir"]), git(&["rev-parse", "--git-common-dir"])].into_iter().flatten() {
        let dir = std::path::PathBuf::from(dir);
        watched.extend([dir.join("HEAD"), dir.join("index"), dir.join("refs").join("heads"), dir.join("packed-refs")]);
    }
    for path in watched.iter().filter(|p| p.exists()) {
        println!("cargo:rerun-if-changed={}", path.display());
    }
    let commit = match git(&["rev-parse", "--short=12", "HEAD"]) {
        // --no-optional-locks: no index refresh, which would itself look like a change next build.
        Some(hash) if git(&["--no-optional-locks", "status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty()) => format!("{hash}-dirty"),
        Some(hash) => hash,
        None => "unknown".into(),
    };
    println!("cargo:rustc-env=REDM_GIT_COMMIT={commit}");
}
