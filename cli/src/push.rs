//! `pushgen push`: one push from the command line, for people exploring the physics.

use anyhow::{Context, bail};
use clap::Args;
use pushgen_sim::world::{DEFAULT_HEIGHT, DEFAULT_MASS, DEFAULT_MU_FINGER, DEFAULT_MU_TABLE};
use pushgen_sim::{
    CuboidParams, CuboidSize, PhysicsParams, Pose2, PushWorld, SceneState, Shape, Vec2,
};
use serde_json::json;

/// Flags of `pushgen push`. The cuboid's centre is at the origin before the push.
#[derive(Args, Debug)]
pub struct PushArgs {
    /// Footprint in cm, e.g. 6x14 (each side 3..=30).
    #[arg(long, env = "PUSHGEN_SIZE")]
    size: String,
    /// The pushed object: cuboid, ellipsoid or capsule (the curved shapes are as tall as
    /// their short side; --height is the cuboid's).
    #[arg(long, env = "PUSHGEN_SHAPE", default_value_t = Shape::Cuboid)]
    shape: Shape,
    /// Orientation of the long axis from +x, degrees.
    #[arg(long, env = "PUSHGEN_ORI", allow_hyphen_values = true)]
    ori: f64,
    /// Fingertip start X,Y in metres.
    #[arg(long, env = "PUSHGEN_FINGERTIP", allow_hyphen_values = true)]
    fingertip: String,
    /// Push direction DX,DY (any length; normalised).
    #[arg(long, env = "PUSHGEN_DIR", allow_hyphen_values = true)]
    dir: String,
    /// Push distance, m.
    #[arg(long, env = "PUSHGEN_DIST")]
    dist: f64,
    /// Cuboid height, m.
    #[arg(long, env = "PUSHGEN_HEIGHT", default_value_t = DEFAULT_HEIGHT)]
    height: f64,
    /// Cuboid mass, kg.
    #[arg(long, env = "PUSHGEN_MASS", default_value_t = DEFAULT_MASS)]
    mass: f64,
    /// Table-cuboid friction coefficient.
    #[arg(long, env = "PUSHGEN_MU_TABLE", default_value_t = DEFAULT_MU_TABLE)]
    mu_table: f64,
    /// Fingertip-cuboid friction coefficient.
    #[arg(long, env = "PUSHGEN_MU_FINGER", default_value_t = DEFAULT_MU_FINGER)]
    mu_finger: f64,
    /// Centre of mass from the footprint's centre, m, along the long axis and across it.
    #[arg(
        long,
        env = "PUSHGEN_COM_OFFSET",
        allow_hyphen_values = true,
        default_value = "0,0"
    )]
    com_offset: String,
    /// Print one JSON object instead of text.
    #[arg(long, env = "PUSHGEN_JSON")]
    json: bool,
}

/// Parses "X,Y" into a vector; `what` names the flag in errors.
pub fn parse_pair(text: &str, what: &str) -> anyhow::Result<Vec2> {
    let (a, b) = text
        .split_once(',')
        .with_context(|| format!("--{what} expects two numbers X,Y, got {text:?}"))?;
    let parse = |s: &str| {
        s.trim()
            .parse::<f64>()
            .with_context(|| format!("--{what}: {s:?} is not a number"))
    };
    Ok(Vec2::new(parse(a)?, parse(b)?))
}

pub fn run(a: PushArgs) -> anyhow::Result<()> {
    let size = CuboidSize::parse_cm(&a.size)?;
    let start = parse_pair(&a.fingertip, "fingertip")?;
    let dir = parse_pair(&a.dir, "dir")?;
    if dir.norm() == 0.0 || !dir.norm().is_finite() {
        bail!("--dir must be a non-zero direction, got {:?}", a.dir);
    }
    if !(a.dist.is_finite() && (0.0..=1.0).contains(&a.dist)) {
        bail!("--dist must be between 0 and 1 m, got {}", a.dist);
    }
    let params = CuboidParams {
        size,
        shape: a.shape,
        height: a.height,
        mass: a.mass,
        mu_table: a.mu_table,
        mu_finger: a.mu_finger,
        com_offset_m: {
            let offset = parse_pair(&a.com_offset, "com-offset")?;
            [offset.x, offset.y]
        },
    };
    let world = PushWorld::new(params, PhysicsParams::default())?;
    let before = SceneState {
        cuboid: Pose2::from_deg(0.0, 0.0, a.ori),
        fingertip: start,
    };
    let out = world.push(&before, dir.normalized().scale(a.dist))?;
    let pose = |p: &Pose2| json!({"x": p.x, "y": p.y, "ori_deg": p.ori_deg()});
    let after = out.after;
    let delta_deg = (after.cuboid.theta - before.cuboid.theta).to_degrees();
    if a.json {
        let v = json!({
            "size_cm": [size.cm().0, size.cm().1],
            "shape": a.shape.name(),
            "before": pose(&before.cuboid),
            "after": pose(&after.cuboid),
            "delta_ori_deg": delta_deg,
            "fingertip_before": [before.fingertip.x, before.fingertip.y],
            "fingertip_after": [after.fingertip.x, after.fingertip.y],
            "fingertip_travel_m": out.travel,
            "contact": out.contact,
            "fast_path": out.fast_path,
            "settled": out.settled,
            "steps": out.steps,
        });
        println!("{v}");
    } else {
        let c = |p: &Pose2| {
            format!(
                "x {:+.4} m  y {:+.4} m  ori {:7.3} deg",
                p.x,
                p.y,
                p.ori_deg()
            )
        };
        println!("{} {size} cm", a.shape);
        println!("before  {}", c(&before.cuboid));
        println!("after   {}", c(&after.cuboid));
        println!("turned  {delta_deg:+.3} deg");
        println!(
            "fingertip ({:+.4}, {:+.4}) -> ({:+.4}, {:+.4}) m, travel {:.4} m, {}",
            before.fingertip.x,
            before.fingertip.y,
            after.fingertip.x,
            after.fingertip.y,
            out.travel,
            if out.contact { "contact" } else { "no contact" }
        );
    }
    Ok(())
}
