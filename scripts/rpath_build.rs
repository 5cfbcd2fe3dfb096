//! Shared build script of the crates that link libtorch: embeds libtorch's library folder as an
//! rpath, so binaries, tests and benches run without LD_LIBRARY_PATH, whichever LIBTORCH built them.
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
