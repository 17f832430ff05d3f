//! Golden digest: a fixed sequence of 100 random pushes must give the same bits forever, on
//! every machine. A change here means a change of physics, not a refactor: update the digest
//! only on purpose, and say why in the commit.

use pushgen_sim::world::FINGERTIP_RADIUS;
use pushgen_sim::{
    CuboidParams, CuboidSize, PhysicsParams, Pose2, PushAction, PushWorld, SceneState, Vec2,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};

fn digest_of_100_pushes(seed: u64) -> (String, usize) {
    let w = PushWorld::new(
        CuboidParams::new(CuboidSize::from_cm(6.0, 14.0).unwrap()),
        PhysicsParams::default(),
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut h = Sha256::new();
    let mut contacts = 0;
    let mut scene = SceneState {
        cuboid: Pose2::default(),
        fingertip: Vec2::new(0.0, -0.06),
    };
    for _ in 0..100 {
        // Mostly continue from where the last push left things; re-seat the fingertip near the
        // cuboid when it wandered off, as a rollout would.
        if w.footprint(scene.cuboid).distance_to_point(scene.fingertip) > 0.06 {
            loop {
                let f = scene.cuboid.centre()
                    + Vec2::new(rng.random_range(-0.12..0.12), rng.random_range(-0.12..0.12));
                let d = w.footprint(scene.cuboid).distance_to_point(f);
                if d > FINGERTIP_RADIUS && d < FINGERTIP_RADIUS + 0.02 {
                    scene.fingertip = f;
                    break;
                }
            }
        }
        let action = PushAction::ALL[rng.random_range(0..8)];
        let out = w
            .push(&scene, action.displacement(w.cuboid().size, &scene))
            .unwrap();
        contacts += out.contact as usize;
        scene = out.after;
        for v in [
            scene.cuboid.x,
            scene.cuboid.y,
            scene.cuboid.theta,
            scene.fingertip.x,
            scene.fingertip.y,
        ] {
            h.update(v.to_le_bytes());
        }
        h.update([out.contact as u8]);
    }
    let hex: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    (hex, contacts)
}

#[test]
fn golden_digest_of_100_random_pushes() {
    let (hex, contacts) = digest_of_100_pushes(2026);
    assert!(
        contacts > 30,
        "the sequence must exercise the physics: {contacts} contacts"
    );
    assert_eq!(hex, GOLDEN, "physics results changed");
}

#[test]
fn rerunning_gives_identical_bits() {
    assert_eq!(digest_of_100_pushes(5), digest_of_100_pushes(5));
}

const GOLDEN: &str = "ed377e8e5e4d22293336b64a46af33801d70381b8f1a4e71a90192c650dd53a5";
