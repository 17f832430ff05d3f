//! The `pushgen-worker` binary as an operator starts it (this test also makes `cargo test`
//! build the binary that the whole-system tests in `tests/` start).

use std::process::Command;

#[test]
fn without_a_token_it_says_where_to_get_one() {
    let out = Command::new(env!("CARGO_BIN_EXE_pushgen-worker"))
        .args(["--endpoint", "http://127.0.0.1:1"])
        .env_remove("PUSHGEN_TOKEN")
        .env_remove("PUSHGEN_TOKEN_FILE")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--token-file") && err.contains("pushgen up"),
        "{err}"
    );
}

#[test]
fn a_missing_token_file_is_named() {
    let out = Command::new(env!("CARGO_BIN_EXE_pushgen-worker"))
        .args([
            "--endpoint",
            "http://127.0.0.1:1",
            "--token-file",
            "/nonexistent/token",
        ])
        .env_remove("PUSHGEN_TOKEN")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/token"), "{err}");
}
