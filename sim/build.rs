//! Embeds the MuJoCo library folder (MUJOCO_DYNAMIC_LINK_DIR, set by .cargo/config.toml) as an
//! rpath of this crate's tests, examples and benches, so that they find libmujoco.so.3.17.0
//! without LD_LIBRARY_PATH.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
