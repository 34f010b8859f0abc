//! The loop delay and a slow detector as a user runs them: `qloop sim --delay-steps 3
//! --bandwidth 5` and `qloop control` as separate processes on loopback; the recording
//! resimulates bit for bit, replays through the compensated greedy rule (whose filter undoes
//! the detector) control for control, and the uncompensated rule is told apart; the networks,
//! trained on the ideal loop, refuse both.

mod common;
use common::{json, qloop, sim_and_control};

#[test]
fn a_delayed_loop_through_a_slow_detector_records_replays_and_resimulates() {
    let dir = std::env::temp_dir().join(format!("qloop-delay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rec = dir.join("delay.mcap");
    let sim_args = ["--delay-steps", "3", "--bandwidth", "5", "--steps", "40"];
    sim_and_control("delay", &sim_args, "greedy", 2, &rec);
    let rec = rec.to_str().unwrap();
    let resim = json(&["resim", rec, "--json"]);
    assert!(resim["divergence"].is_null(), "{resim}");
    assert_eq!(resim["compared"], 160, "{resim}");
    let replay = json(&["replay", rec, "--policy", "greedy", "--json"]);
    assert!(replay["divergence"].is_null(), "{replay}");
    assert_eq!(replay["compared"], 80, "{replay}");
    let out = qloop()
        .args(["replay", rec, "--policy", "greedy=uncompensated"])
        .output()
        .unwrap();
    assert!(
        !out.status.success(),
        "the uncompensated rule replayed the compensated one"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The networks were trained on the ideal loop: asked to serve a delayed one, or a record
/// through a slow detector, they say so before any node starts.
#[test]
fn the_networks_refuse_a_loop_they_were_not_trained_on() {
    common::fails_with(
        &[
            "demo",
            "--policy",
            "transformer",
            "--episodes",
            "2",
            "--delay-steps",
            "2",
        ],
        "trained on a loop without delay",
    );
    common::fails_with(
        &[
            "demo",
            "--policy",
            "transformer",
            "--episodes",
            "2",
            "--bandwidth",
            "5",
        ],
        "trained on an ideal detector",
    );
}
