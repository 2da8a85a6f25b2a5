//! With feature `sim` the extension links libmujoco.so.3.17.0 (through the `sim` crate), and a
//! link argument of a library's build script does not reach the packages that depend on it, so
//! this one gives the extension its rpaths: the `mujoco` wheel's folder in the same
//! site-packages (the extension is `site-packages/autointervene/autointervene.abi3.so`, so
//! `$ORIGIN/../mujoco`, which holds the library), then the build's own MuJoCo folder
//! (MUJOCO_DYNAMIC_LINK_DIR, set by .cargo/config.toml to .venv/mujoco-lib).
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if std::env::var_os("CARGO_FEATURE_SIM").is_none() {
        return;
    }
    println!("cargo::rustc-link-arg=-Wl,-rpath,$ORIGIN/../mujoco");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
