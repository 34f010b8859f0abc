//! Nodes listen only where told: a controller, a recorder and the simulator as separate
//! processes in the default topology; the connecting nodes hold no listening socket at all and
//! the simulator listens only on its endpoint (read from the process's own file descriptors
//! and the kernel's socket tables, Linux only).

mod common;
use common::{Guard, qloop};

use std::collections::BTreeSet;
use std::process::Stdio;
use std::time::{Duration, Instant};

/// Inodes of the sockets that process `pid` holds.
fn socket_inodes(pid: u32) -> BTreeSet<u64> {
    let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/fd")) else {
        return BTreeSet::new();
    };
    dir.filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
        .filter_map(|target| {
            let t = target.to_string_lossy().into_owned();
            t.strip_prefix("socket:[")?.strip_suffix(']')?.parse().ok()
        })
        .collect()
}

/// Local ports of the listening TCP sockets (IPv4 and IPv6) among `inodes`.
fn listening_ports(inodes: &BTreeSet<u64>) -> Vec<u16> {
    let mut ports = Vec::new();
    for table in ["/proc/net/tcp", "/proc/net/tcp6"] {
        let Ok(text) = std::fs::read_to_string(table) else {
            continue;
        };
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split_whitespace().collect();
            // local_address rem_address st ... inode (10th field)
            if f.len() > 9 && f[3] == "0A" && f[9].parse().is_ok_and(|i: u64| inodes.contains(&i)) {
                let port = f[1]
                    .rsplit(':')
                    .next()
                    .and_then(|p| u16::from_str_radix(p, 16).ok());
                ports.extend(port);
            }
        }
    }
    ports
}

#[test]
fn connecting_nodes_listen_nowhere_and_the_simulator_only_on_its_endpoint() {
    if !std::path::Path::new("/proc/net/tcp").exists() {
        eprintln!("SKIP: no /proc/net/tcp on this system");
        return;
    }
    let port = transport::free_loopback_port().unwrap();
    let endpoint = transport::loopback_endpoint(port);
    let dir = std::env::temp_dir().join(format!("qloop-confine-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let node = |args: &[&str]| {
        Guard(
            qloop()
                .args(args)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
        )
    };
    let sim = node(&[
        "sim",
        "--listen",
        &endpoint,
        "--run",
        "confine",
        "--episodes",
        "1000",
        "--steps",
        "1000",
    ]);
    let rec_path = dir.join("r.mcap");
    let recorder = node(&[
        "record",
        "--connect",
        &endpoint,
        "--run",
        "confine",
        "--duration-s",
        "20",
        "-o",
        rec_path.to_str().unwrap(),
    ]);
    let controller = node(&[
        "control",
        "--connect",
        &endpoint,
        "--run",
        "confine",
        "--policy",
        "zero",
    ]);
    // Wait until the run is under way (the controller's sockets are all open by then).
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut connected = false;
    while Instant::now() < deadline && !connected {
        std::thread::sleep(Duration::from_millis(200));
        connected = !socket_inodes(controller.0.id()).is_empty()
            && !socket_inodes(recorder.0.id()).is_empty();
    }
    assert!(connected, "the nodes did not connect");
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(
        listening_ports(&socket_inodes(sim.0.id())),
        vec![port],
        "the simulator listens only on its endpoint"
    );
    for (what, child) in [("controller", &controller), ("recorder", &recorder)] {
        let ports = listening_ports(&socket_inodes(child.0.id()));
        assert!(ports.is_empty(), "the {what} listens on {ports:?}");
    }
    drop((controller, recorder, sim));
    std::fs::remove_dir_all(&dir).ok();
}
