//! Embeds the MuJoCo library folder (MUJOCO_DYNAMIC_LINK_DIR, set by .cargo/config.toml to
//! .venv/mujoco-lib, made by scripts/setup-mujoco.sh) as an rpath of the binary and of this
//! package's tests, so that `autointervene` finds libmujoco.so.3.17.0 (the `sim` crate links it
//! dynamically) without LD_LIBRARY_PATH. A link argument of a library's build script does not
//! reach the binaries of the packages that depend on it, so this one repeats sim/build.rs.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
