//! The artifact path on a local directory (plain path and file:// URL) and in memory.

mod common;

use pushgen_artifacts::ArtifactStore;
use pushgen_e2e::files_under;

#[tokio::test]
async fn local_directory_store_passes_the_artifact_path() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("artifacts");
    let store = ArtifactStore::open(root.to_str().unwrap()).unwrap();
    common::exercise_store(&store, "c1").await;
    // Objects are plain files under the directory, at their keys; no staging files remain.
    let shard = root.join("campaigns/c1/shards/6x14/000000-000002.safetensors");
    assert!(shard.is_file(), "{}", shard.display());
    let leftovers: Vec<_> = files_under(&root)
        .into_iter()
        .filter(|p| p.to_string_lossy().contains('#'))
        .collect();
    assert!(leftovers.is_empty(), "staging files left: {leftovers:?}");
}

#[tokio::test]
async fn file_url_store_passes_the_artifact_path() {
    let dir = tempfile::tempdir().unwrap();
    let url = format!("file://{}", dir.path().join("a b").display()).replace(' ', "%20");
    let store = ArtifactStore::open(&url).unwrap();
    common::exercise_store(&store, "c2").await;
    assert!(dir.path().join("a b/campaigns/c2/manifest.json").is_file());
}

#[tokio::test]
async fn memory_store_passes_the_artifact_path() {
    common::exercise_store(&ArtifactStore::in_memory(), "c3").await;
}
