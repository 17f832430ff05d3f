//! Link settings for libtorch, which torch-sys found (`DEP_TCH_LIBTORCH_LIB`, exported by
//! torch-sys's build script through its `links = "tch"` key):
//!
//! - an rpath to that directory in every binary, test and example of this crate, so they find
//!   `libtorch*.so` at run time without LD_LIBRARY_PATH;
//! - `libtorch_cuda` kept as a dependency even though no symbol of it is referenced (the
//!   linker's `--as-needed` would drop it, and without it libtorch sees no CUDA device), when
//!   the libtorch has one.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    match std::env::var("DEP_TCH_LIBTORCH_LIB") {
        Ok(dir) => {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
            if std::path::Path::new(&dir).join("libtorch_cuda.so").exists() {
                println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
            }
        }
        Err(_) => println!(
            "cargo:warning=torch-sys did not report its libtorch directory; \
             run scripts/setup-torch.sh, or set LD_LIBRARY_PATH to torch/lib at run time"
        ),
    }
}
