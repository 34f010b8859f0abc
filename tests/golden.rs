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

/// What a hostile peer would have put on a run's keys while it was recorded: a spec of the next
/// episode with another seed, garbage on every key, a control from a controller that was not
/// active, a NaN control, an out-of-bounds control, and a measurement naming another spec.
/// Replay and resim read the recording by the protocol's rules: they still pass bit for bit, and
/// they count what they left out.
#[test]
fn input_the_protocol_refuses_is_left_out_of_replay_and_resim() {
    use messages::Wire;
    use messages::v1;
    use prost::Message;
    use recordings::RecordedMessage;
    let f = golden()
        .into_iter()
        .find(|p| p.ends_with("qubit-named.mcap"))
        .unwrap();
    let clean = read_recording(&f).unwrap();
    let mut rec = clean.clone();
    let topic_of = |what: &str| {
        let m = rec
            .messages
            .iter()
            .find(|m| m.topic.ends_with("/measurement"))
            .unwrap();
        m.topic.replace("/measurement", &format!("/{what}"))
    };
    let (spec_topic, control_topic, m_topic) = (
        topic_of("spec"),
        topic_of("control"),
        topic_of("measurement"),
    );
    let first_spec = rec
        .messages
        .iter()
        .find(|m| m.topic == spec_topic)
        .unwrap()
        .clone();
    let first_control = rec
        .messages
        .iter()
        .find(|m| m.topic == control_topic)
        .unwrap()
        .clone();
    let first_m = rec
        .messages
        .iter()
        .find(|m| m.topic == m_topic)
        .unwrap()
        .clone();
    let msg = |topic: &str, data: Vec<u8>| RecordedMessage {
        topic: topic.to_string(),
        data,
        ..first_spec.clone()
    };
    // A spoofed spec for episode 0 with another noise seed, put before the simulator's own.
    let mut spoof = v1::EpisodeSpec::decode_bytes(&first_spec.data).unwrap();
    spoof.seed ^= 1;
    let mut injected = vec![msg(&spec_topic, spoof.encode_to_vec())];
    for topic in [&spec_topic, &control_topic, &m_topic, &topic_of("truth")] {
        injected.push(msg(topic, vec![0xff; 9]));
    }
    // Controls for step 0 of episode 0: from an inactive id, NaN, out of bounds, all put before
    // the real one.
    let c0 = v1::Control::decode_bytes(&first_control.data).unwrap();
    let other = |controller: &str, lambda: f64| {
        let mut c = c0.clone();
        c.controller = controller.into();
        c.lambda = vec![lambda];
        c.encode_to_vec()
    };
    injected.push(msg(&control_topic, other("evil", 0.123)));
    injected.push(msg(&control_topic, other(&c0.controller, f64::NAN)));
    injected.push(msg(&control_topic, other(&c0.controller, 1e6)));
    // Measurement 0 again, naming another spec and with another record.
    let mut foreign = v1::Measurement::decode_bytes(&first_m.data).unwrap();
    assert_ne!(
        foreign.spec_digest, 0,
        "the golden recording names its specs"
    );
    assert!(
        !foreign.active.is_empty(),
        "the golden recording names its active controller"
    );
    foreign.spec_digest ^= 1;
    foreign.dr[0] += 1.0;
    injected.push(msg(&m_topic, foreign.encode_to_vec()));
    let at = rec
        .messages
        .iter()
        .position(|m| m.topic == spec_topic)
        .unwrap();
    rec.messages.splice(at..at, injected);

    let clean_replay = replay(&clean, None, None, 0.0).unwrap();
    let r = replay(&rec, None, None, 0.0).unwrap();
    assert!(r.divergence.is_none(), "{:?}", r.divergence);
    assert_eq!(r.compared, clean_replay.compared);
    let s = resim(&rec).unwrap();
    assert!(s.divergence.is_none(), "{:?}", s.divergence);
    assert_eq!(s.compared, resim(&clean).unwrap().compared);
    for (what, n) in [
        ("unserved spec", 1),
        ("undecodable spec", 1),
        ("undecodable control", 1),
        ("undecodable measurement", 1),
        ("undecodable truth", 1),
        ("foreign measurement", 1),
    ] {
        assert_eq!(r.ignored.get(what), Some(&n), "{what}: {:?}", r.ignored);
        assert_eq!(s.ignored.get(what), Some(&n), "{what}: {:?}", s.ignored);
    }
    assert!(
        clean_replay.ignored.is_empty(),
        "{:?}",
        clean_replay.ignored
    );
}
