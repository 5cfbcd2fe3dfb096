//! hmf's build script: the selective scan's autograd glue (csrc/selective_scan.cpp).
include!("../scripts/torch_glue.rs");

fn main() {
    compile_torch_glue("csrc/selective_scan.cpp", "hmf_selective_scan");
}
