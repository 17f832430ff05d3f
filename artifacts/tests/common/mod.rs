//! Helpers shared by the integration tests: sample shards, the store path every backend
//! must pass (put, publish-once, get_verified, list, manifest, verify, corruption detection),
//! (how a test that needs a server or Python says it is skipped: `pushgen_e2e::skip_or_fail`).

#![allow(dead_code)]

use pushgen_artifacts::keys::{eval_key, shard_key};
use pushgen_artifacts::shard::OBS_LEN;
use pushgen_artifacts::{
    ArtifactKind, ArtifactRef, ArtifactStore, Error, Manifest, ShardReader, ShardRecord,
    ShardWriter, SparseImage, sha256_hex, verify_manifest,
};
use pushgen_sim::CuboidSize;

/// A shard of `seqs` sequences of 3 steps each, values a function of (seed, record, index).
pub fn sample_shard(size: &str, begin: u64, seqs: u64, seed: u32) -> ShardWriter {
    let size = CuboidSize::parse_cm(size).unwrap();
    let mut w = ShardWriter::new(size, begin, begin + seqs);
    let mut obs = vec![0.0f32; OBS_LEN];
    let mut i = 0u32;
    for s in begin..begin + seqs {
        for t in 0..3 {
            for (j, o) in obs.iter_mut().enumerate() {
                let h = (j as u32).wrapping_mul(2654435761) ^ i.wrapping_mul(40503) ^ seed;
                // Sparse, like a segmented depth image: most pixels zero.
                *o = if h.is_multiple_of(7) {
                    (h % 2001) as f32 * 1e-4 - 0.1
                } else {
                    0.0
                };
            }
            let f = i as f32;
            w.push(&ShardRecord {
                image: SparseImage::from_dense(&obs).pixels(),
                action: [0.01 * (f % 3.0), 0.02 - 0.01 * (f % 5.0)],
                state: [0.001 * f, -0.002 * f, 0.1 * f, -0.1, -0.2 + 0.001 * f],
                state_index: 147_000 + i as i64,
                q_values: [f, -f, 0.5, 1.5, -20.0, 10.0, 2.25, -0.125],
                sequence_id: s as i64,
                step_id: t,
            })
            .unwrap();
            i += 1;
        }
    }
    w
}

/// Replaces the object at `key` with `bytes` as damage at rest would, whatever the backend:
/// delete, then publish again.
pub async fn replace_at_rest(store: &ArtifactStore, key: &str, bytes: Vec<u8>) {
    store.delete(key).await.unwrap();
    store
        .put(key, bytes, ArtifactKind::Report, 0)
        .await
        .unwrap();
}

/// Runs the whole artifact path against `store`, under campaign `campaign`.
pub async fn exercise_store(store: &ArtifactStore, campaign: &str) {
    // Shards through the writer, read back through the verified reader.
    let a = sample_shard("6x14", 0, 2, 1);
    let b = sample_shard("6x14", 2, 3, 2);
    let ra = a.write(store, campaign).await.unwrap();
    let rb = b.write(store, campaign).await.unwrap();
    assert_eq!(
        ra.key,
        shard_key(campaign, CuboidSize::parse_cm("6x14").unwrap(), 0, 2)
    );
    assert_eq!((ra.kind, ra.records), (ArtifactKind::Shard, 6));
    let back = ShardReader::load(store, &rb).await.unwrap();
    assert_eq!(back.len(), 9);
    assert_eq!(back.meta(), b.meta());
    assert_eq!(store.get_verified(&ra).await.unwrap(), a.to_bytes());

    // Publish once: a retried job rewrites the same key with the same bytes and gets the same
    // reference; other bytes are refused, naming the key and both sha256s, and the object
    // keeps its first bytes.
    assert_eq!(a.write(store, campaign).await.unwrap(), ra);
    let other_bytes = sample_shard("6x14", 0, 2, 9).to_bytes();
    match store
        .put(&ra.key, other_bytes.clone(), ArtifactKind::Shard, 6)
        .await
    {
        Err(e @ Error::AlreadyPublished { .. }) => {
            let text = e.to_string();
            let Error::AlreadyPublished {
                key,
                existing_sha256,
                new_sha256,
            } = e
            else {
                unreachable!()
            };
            assert_eq!(key, ra.key);
            assert_eq!(existing_sha256, ra.sha256);
            assert_eq!(new_sha256, sha256_hex(&other_bytes));
            assert!(
                text.contains(&ra.key)
                    && text.contains(&ra.sha256)
                    && text.contains(&new_sha256)
                    && text.contains("never changes"),
                "{text}"
            );
        }
        other => panic!("a rewrite with other bytes must be refused, got {other:?}"),
    }
    assert_eq!(store.get_verified(&ra).await.unwrap(), a.to_bytes());

    // Another kind of artifact, and a key in another campaign that must not be listed.
    let ek = eval_key(campaign, "baseline", CuboidSize::parse_cm("6x14").unwrap());
    let re = store
        .put(&ek, b"{\"x\":1}\n".to_vec(), ArtifactKind::Eval, 50)
        .await
        .unwrap();
    let other = format!("{campaign}0");
    store
        .put(
            &format!("campaigns/{other}/eval/x.json"),
            b"{}".to_vec(),
            ArtifactKind::Eval,
            0,
        )
        .await
        .unwrap();

    let listed = store.list(&format!("campaigns/{campaign}/")).await.unwrap();
    let keys: Vec<&str> = listed.iter().map(|o| o.key.as_str()).collect();
    assert_eq!(keys, vec![ek.as_str(), ra.key.as_str(), rb.key.as_str()]);
    assert_eq!(listed[1].size_bytes, ra.size_bytes);
    assert!(
        store
            .list(&format!("campaigns/{campaign}/none"))
            .await
            .unwrap()
            .is_empty()
    );
    let shards = store
        .list(&format!("campaigns/{campaign}/shards"))
        .await
        .unwrap();
    assert_eq!(shards.len(), 2);

    // Manifest: built, written, read back, verified.
    let spec = serde_json::json!({"name": "test", "sequences": 5});
    let refs: Vec<(String, ArtifactRef)> = vec![
        ("job-2".into(), rb.clone()),
        ("job-1".into(), ra.clone()),
        ("job-3".into(), re.clone()),
    ];
    let m = Manifest::build(campaign, spec, refs).unwrap();
    let mref = m.write(store).await.unwrap();
    assert_eq!(mref.key, format!("campaigns/{campaign}/manifest.json"));
    assert_eq!(Manifest::read(store, &mref).await.unwrap(), m);
    assert_eq!(Manifest::read_campaign(store, campaign).await.unwrap(), m);
    let counts = m.dataset_counts();
    assert_eq!((counts.pairs, counts.sequences, counts.shards), (15, 5, 2));
    let v = verify_manifest(store, &m).await.unwrap();
    assert_eq!(v.artifacts, 3);
    assert_eq!(v.bytes, ra.size_bytes + rb.size_bytes + re.size_bytes);

    // Corrupt one shard at rest (same size, one byte flipped) and truncate another artifact:
    // put refuses both, so replace the objects behind the store's back.
    let mut bad = a.to_bytes().to_vec();
    let last = bad.len() - 1;
    bad[last] ^= 0x40;
    replace_at_rest(store, &ra.key, bad).await;
    replace_at_rest(store, &ek, b"{}".to_vec()).await;
    match ShardReader::load(store, &ra).await {
        Err(Error::ChecksumMismatch {
            key,
            expected,
            actual,
        }) => {
            assert_eq!(key, ra.key);
            assert_eq!(expected, ra.sha256);
            assert_ne!(actual, expected);
        }
        other => panic!("a corrupted shard must be refused, got {other:?}"),
    }
    let e = verify_manifest(store, &m).await.unwrap_err().to_string();
    assert!(
        e.contains("2 of 3") && e.contains(&ra.key) && e.contains(&ek),
        "{e}"
    );
    assert!(!e.contains(&format!("{}:", rb.key)), "{e}");

    // Missing objects are NotFound, naming the key.
    store.delete(&rb.key).await.unwrap();
    assert!(!store.exists(&rb.key).await.unwrap());
    match store.get_verified(&rb).await {
        Err(Error::NotFound { key }) => assert_eq!(key, rb.key),
        other => panic!("expected NotFound, got {other:?}"),
    }
}
