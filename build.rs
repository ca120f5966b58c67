//! Provisions two shared libraries from their PyPI wheels, fetched once with
//! `python3 -m pip download` into the target directory:
//!
//! - ONNX Runtime for `ort` (load-dynamic): its path is compiled in as `HIMHA_ORT_DYLIB`;
//!   `ORT_DYLIB_PATH` at run time overrides it. Without network or pip the build still succeeds;
//!   the policy runtime then says what to do.
//! - MuJoCo 3.17.0 for `mujoco-rs` (linked): its directory goes on the link search path (the
//!   `libmujoco.so` that mujoco-rs links against is the linker script in `.cargo/mujoco/`) and
//!   on the rpath, so binaries and tests run without `LD_LIBRARY_PATH`. `HIMHA_MUJOCO_DIR`
//!   (a directory holding `libmujoco.so.3.17.0`) overrides the fetch. Linking needs the
//!   library, so without it the build stops and says exactly what to do.

use std::env;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The runtime `ort` 2.0.0-rc.15 (API level 31) is tested with.
const ORT_VERSION: &str = "1.32.0";
/// The MuJoCo that mujoco-rs 7.0.0 binds (it checks `mj_version() == 3017000`).
const MUJOCO_VERSION: &str = "3.17.0";

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=HIMHA_ORT_OFFLINE");
    println!("cargo:rerun-if-env-changed=HIMHA_MUJOCO_DIR");
    let out_dir = PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    // OUT_DIR is <target>/<profile>/build/<pkg>-<hash>/out: share one copy across profiles.
    let target_dir = out_dir
        .ancestors()
        .nth(4)
        .map(Path::to_owned)
        .unwrap_or_else(|| out_dir.clone());
    provision_ort(&target_dir);
    provision_mujoco(&target_dir);
}

fn provision_ort(target_dir: &Path) {
    let dest = target_dir.join(format!("onnxruntime-{ORT_VERSION}"));
    let lib = dest.join(format!("libonnxruntime.so.{ORT_VERSION}"));
    println!("cargo:rerun-if-changed={}", lib.display());

    if !lib.exists()
        && env::var_os("HIMHA_ORT_OFFLINE").is_none()
        && let Err(e) = fetch(
            &format!("onnxruntime=={ORT_VERSION}"),
            &format!("onnxruntime/capi/libonnxruntime.so.{ORT_VERSION}"),
            &dest,
            &lib,
        )
    {
        println!(
            "cargo:warning=could not fetch onnxruntime=={ORT_VERSION} from PyPI ({e}); \
                 set ORT_DYLIB_PATH to a libonnxruntime.so {ORT_VERSION} at run time"
        );
    }
    let found = if lib.exists() {
        lib.display().to_string()
    } else {
        String::new()
    };
    println!("cargo:rustc-env=HIMHA_ORT_DYLIB={found}");
    println!("cargo:rustc-env=HIMHA_ORT_VERSION={ORT_VERSION}");
}

fn provision_mujoco(target_dir: &Path) {
    let name = format!("libmujoco.so.{MUJOCO_VERSION}");
    let dir = match env::var_os("HIMHA_MUJOCO_DIR") {
        Some(d) => {
            let d = PathBuf::from(d);
            if !d.join(&name).is_file() {
                fail(&format!(
                    "HIMHA_MUJOCO_DIR={} does not hold {name}",
                    d.display()
                ));
            }
            d
        }
        None => {
            let dest = target_dir.join(format!("mujoco-{MUJOCO_VERSION}"));
            let lib = dest.join(&name);
            println!("cargo:rerun-if-changed={}", lib.display());
            if !lib.exists()
                && let Err(e) = fetch(
                    &format!("mujoco=={MUJOCO_VERSION}"),
                    &format!("mujoco/{name}"),
                    &dest,
                    &lib,
                )
            {
                fail(&format!(
                    "could not fetch mujoco=={MUJOCO_VERSION} from PyPI: {e}"
                ));
            }
            dest
        }
    };
    let dir = dir.canonicalize().unwrap_or(dir);
    println!("cargo:rustc-link-search=native={}", dir.display());
    // Every binary, test and bench of the package finds the library where it was linked.
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    println!("cargo:rustc-env=HIMHA_MUJOCO_DIR={}", dir.display());
}

/// Stops the build with what to do about a missing MuJoCo.
fn fail(why: &str) -> ! {
    eprintln!(
        "\nerror: himha links MuJoCo {MUJOCO_VERSION} (libmujoco.so.{MUJOCO_VERSION}) and it is \
         not available: {why}.\n\
         The build fetches it with `python3 -m pip download mujoco=={MUJOCO_VERSION} --no-deps \
         --only-binary=:all:` (needs python3, pip and PyPI).\n\
         On an offline machine: fetch that wheel elsewhere with the same command, copy it over, \
         unzip it (`python3 -m zipfile -e mujoco-{MUJOCO_VERSION}-*.whl wheel/`) and build with \
         HIMHA_MUJOCO_DIR=$PWD/wheel/mujoco (the folder holding libmujoco.so.{MUJOCO_VERSION}).\n\
         An installed `pip install mujoco=={MUJOCO_VERSION}` works too: HIMHA_MUJOCO_DIR=\"$(python3 \
         -c 'import mujoco, os; print(os.path.dirname(mujoco.__file__))')\".\n"
    );
    std::process::exit(1);
}

/// Downloads the wheel `spec` (e.g. `mujoco==3.17.0`) and extracts `member` to `lib`.
fn fetch(spec: &str, member: &str, dest: &Path, lib: &Path) -> Result<(), String> {
    let mut staging = dest.as_os_str().to_owned();
    staging.push(".partial");
    let staging = PathBuf::from(staging);
    let _ = std::fs::remove_dir_all(&staging);
    std::fs::create_dir_all(&staging).map_err(|e| e.to_string())?;
    let python = env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let status = Command::new(&python)
        .args([
            "-m",
            "pip",
            "download",
            "--quiet",
            "--no-deps",
            "--only-binary=:all:",
        ])
        .arg(spec)
        .arg("-d")
        .arg(&staging)
        .status()
        .map_err(|e| format!("{python}: {e}"))?;
    if !status.success() {
        return Err(format!("pip download exited with {status}"));
    }
    let wheel = std::fs::read_dir(&staging)
        .map_err(|e| e.to_string())?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "whl"))
        .ok_or("pip downloaded no wheel")?;
    // A wheel is a zip; Python's zipfile saves a Rust zip dependency in the build.
    let script = "import sys, zipfile, shutil\n\
                  with zipfile.ZipFile(sys.argv[1]) as z, z.open(sys.argv[2]) as src, \
                  open(sys.argv[3], 'wb') as dst:\n    shutil.copyfileobj(src, dst)\n";
    let extracted = staging.join(lib.file_name().unwrap());
    let status = Command::new(&python)
        .args(["-c", script])
        .arg(&wheel)
        .arg(member)
        .arg(&extracted)
        .status()
        .map_err(|e| e.to_string())?;
    if !status.success() {
        return Err(format!(
            "could not extract {member} from {}",
            wheel.display()
        ));
    }
    std::fs::create_dir_all(dest).map_err(|e| e.to_string())?;
    // Rename last, so a half-written library is never taken for a good one.
    std::fs::rename(&extracted, lib).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(&staging);
    Ok(())
}
