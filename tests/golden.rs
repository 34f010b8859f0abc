//! The golden recordings under `recordings/golden/` replay and re-simulate bit for bit; a
//! tampered copy does not.

use qloop::replay::{replay, resim};
use recordings::{read_bytes, read_recording};
use std::path::PathBuf;

fn golden() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("recordings/golden");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    assert!(
        files.len() >= 3,
        "golden recordings missing in {}",
        dir.display()
    );
    files
}

#[test]
fn golden_recordings_replay_bit_for_bit() {
    for f in golden() {
        let rec = read_recording(&f).unwrap();
        assert!(rec.damage.is_none(), "{}: {:?}", f.display(), rec.damage);
        let c = replay(&rec, None, None, 0.0).unwrap();
        assert!(
            c.divergence.is_none(),
            "{}: {:?}",
            f.display(),
            c.divergence
        );
        assert!(
            c.compared >= 100,
            "{}: only {} controls compared",
            f.display(),
            c.compared
        );
    }
}

#[test]
fn golden_recordings_resimulate_bit_for_bit() {
    for f in golden() {
        let c = resim(&read_recording(&f).unwrap()).unwrap();
        assert!(
            c.divergence.is_none(),
            "{}: {:?}",
            f.display(),
            c.divergence
        );
        assert!(
            c.compared >= 200,
            "{}: only {} values compared",
            f.display(),
            c.compared
        );
    }
}

#[test]
fn a_tampered_recording_fails_both_checks() {
    use messages::Wire;
    use prost::Message;
    let f = &golden()[golden().len() - 1];
    let mut rec = read_bytes(&std::fs::read(f).unwrap()).unwrap();
    // Flip the last bit of one measurement's dr: resim must notice.
    let i = rec
        .messages
        .iter()
        .position(|m| m.topic.ends_with("/measurement"))
        .unwrap();
    let mut m = messages::v1::Measurement::decode_bytes(&rec.messages[i].data).unwrap();
    m.dr[0] = f64::from_bits(m.dr[0].to_bits() ^ 1);
    rec.messages[i].data = m.encode_to_vec();
    let c = resim(&rec).unwrap();
    let d = c.divergence.expect("resim missed a one-ulp change");
    assert_eq!(d.what, "dr[0]");
    // A record the greedy controller did not see makes replay diverge (a one-ulp change may
    // leave a saturated control unchanged, so change it by one unit).
    let topic = rec.messages[i].topic.clone();
    let j = rec
        .messages
        .iter()
        .enumerate()
        .filter(|(_, m)| m.topic == topic)
        .nth(10)
        .unwrap()
        .0;
    let mut m = messages::v1::Measurement::decode_bytes(&rec.messages[j].data).unwrap();
    m.dr[0] += 1.0;
    rec.messages[j].data = m.encode_to_vec();
    let d = replay(&rec, None, None, 0.0)
        .unwrap()
        .divergence
        .expect("replay missed a changed record");
    assert!(d.step >= 10, "{d:?}");
}
