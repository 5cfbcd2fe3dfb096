// The build steps of a crate with C++ autograd glue, `include!`d by its build.rs: libtorch's
// library folder as an rpath (as scripts/rpath_build.rs does for the other crates), and the glue
// compiled against the same libtorch's headers.

/// Compile `source` (a path relative to the crate) into the static library `name`.
fn compile_torch_glue(source: &str, name: &str) {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    println!("cargo:rerun-if-changed={source}");
    let lib = std::path::PathBuf::from(
        std::env::var("DEP_TCH_LIBTORCH_LIB")
            .expect("torch-sys names libtorch's library folder (DEP_TCH_LIBTORCH_LIB)"),
    );
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    let include = lib
        .parent()
        .expect("libtorch's lib folder has a parent")
        .join("include");
    // the ABI torch-sys compiled its own C++ with
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".to_owned());
    cc::Build::new()
        .cpp(true)
        .file(source)
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .flag("-std=c++17")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        // at::parallel_for is an OpenMP region in the headers: without it, one thread
        .flag("-fopenmp")
        // libtorch's headers warn under C++17 (bit-field initialisers); they are not ours
        .flag("-w")
        .opt_level(2)
        .compile(name);
}
