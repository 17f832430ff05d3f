//! A full disk under a local artifact directory (a 64 KiB tmpfs this test mounts; it says it
//! is skipped where mounting is not permitted): a put that does not fit fails with
//! [`Error::StorageFull`], naming the key and saying there is no space, and leaves nothing
//! behind: no object under its key, no staging file; what was published before is intact and
//! the store takes small objects again.

mod common;

use pushgen_artifacts::{ArtifactKind, ArtifactStore, Error};
use pushgen_e2e::files_under;
use std::path::Path;
use std::process::Command;

/// A tmpfs mounted on a temporary directory; unmounted when dropped.
struct Tmpfs {
    dir: tempfile::TempDir,
}

impl Tmpfs {
    /// Mounts a tmpfs of `size` (`mount -o size=...`); `Err` says why it could not.
    fn mount(size: &str) -> Result<Self, String> {
        let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir.path())
            .output()
            .map_err(|e| format!("cannot run mount: {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "mount -t tmpfs failed (needs root or CAP_SYS_ADMIN): {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        Ok(Self { dir })
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(self.dir.path()).status();
    }
}

#[tokio::test]
async fn a_full_disk_is_named_and_leaves_no_partial_object() {
    let test = "a_full_disk_is_named_and_leaves_no_partial_object";
    let disk = match Tmpfs::mount("64k") {
        Ok(d) => d,
        Err(reason) => return pushgen_e2e::skip_or_fail("PUSHGEN_REQUIRE_TMPFS", test, &reason),
    };
    let store = ArtifactStore::open(disk.path().to_str().unwrap()).unwrap();
    let small = store
        .put(
            "campaigns/c/eval/baseline/6x14.json",
            b"{\"trials\":50}\n".to_vec(),
            ArtifactKind::Eval,
            50,
        )
        .await
        .unwrap();

    let key = "campaigns/c/shards/6x14/000000-000050.safetensors";
    let err = store
        .put(key, vec![7u8; 1 << 20], ArtifactKind::Shard, 50)
        .await
        .unwrap_err();
    let text = err.to_string();
    assert!(
        matches!(&err, Error::StorageFull { op: "put", key: k, .. } if k == key),
        "{err:?}"
    );
    assert!(text.contains(key) && text.contains("no space"), "{text}");

    // Nothing half-written: no object under the key, no `KEY#N` staging file.
    assert_eq!(
        files_under(disk.path()),
        vec![disk.path().join(&small.key)],
        "the failed put left files behind"
    );
    assert!(!store.exists(key).await.unwrap());
    assert_eq!(
        store.get_verified(&small).await.unwrap().as_ref(),
        b"{\"trials\":50}\n"
    );
    // The space the failed write took is free again.
    store
        .put(
            "campaigns/c/eval/expert/6x14.json",
            b"{}".to_vec(),
            ArtifactKind::Eval,
            0,
        )
        .await
        .unwrap();
    eprintln!("full disk: {text}");
}
