//! Provisions ONNX Runtime's shared library for `ort` (load-dynamic): the pinned PyPI wheel is
//! fetched once with `python3 -m pip download` into the target directory and the library's path
//! is compiled in as `HIMHA_ORT_DYLIB`. `ORT_DYLIB_PATH` at run time overrides it. Without
//! network or pip the build still succeeds; the policy runtime then says what to do.

use std::env;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The runtime `ort` 2.0.0-rc.15 (API level 31) is tested with.
const ORT_VERSION: &str = "1.32.0";

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=HIMHA_ORT_OFFLINE");
    let out_dir = PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    // OUT_DIR is <target>/<profile>/build/<pkg>-<hash>/out: share one copy across profiles.
    let target_dir = out_dir
        .ancestors()
        .nth(4)
        .map(Path::to_owned)
        .unwrap_or_else(|| out_dir.clone());
    let dest = target_dir.join(format!("onnxruntime-{ORT_VERSION}"));
    let lib = dest.join(format!("libonnxruntime.so.{ORT_VERSION}"));
    println!("cargo:rerun-if-changed={}", lib.display());

    if !lib.exists()
        && env::var_os("HIMHA_ORT_OFFLINE").is_none()
        && let Err(e) = fetch(&dest, &lib)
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

fn fetch(dest: &Path, lib: &Path) -> Result<(), String> {
    let staging = dest.with_extension("partial");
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
        .arg(format!("onnxruntime=={ORT_VERSION}"))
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
    let member = format!("onnxruntime/capi/libonnxruntime.so.{ORT_VERSION}");
    let script = "import sys, zipfile, shutil\n\
                  with zipfile.ZipFile(sys.argv[1]) as z, z.open(sys.argv[2]) as src, \
                  open(sys.argv[3], 'wb') as dst:\n    shutil.copyfileobj(src, dst)\n";
    let extracted = staging.join(lib.file_name().unwrap());
    let status = Command::new(&python)
        .args(["-c", script])
        .arg(&wheel)
        .arg(&member)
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
