//! The shipped secure configurations (`config/secure/*.json5`: mutual TLS only, access control
//! at the hub), embedded in the binary, and a role's configuration pointed at a directory of
//! certificates made by [`crate::certs::issue`] (what `--secure DIR` uses).

use crate::{Mode, Result, Role, TransportError};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Where the secure simulator listens and the other nodes connect unless told otherwise.
pub const DEFAULT_TLS_ENDPOINT: &str = "tls/127.0.0.1:7447";

/// The configuration keys that name certificate and key files.
pub(crate) const TLS_FILE_KEYS: [&str; 5] = [
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
];

/// One of the shipped configuration files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShippedConfig {
    /// Its file name under `config/secure/`.
    pub file: &'static str,
    /// Its text.
    pub text: &'static str,
}

const SIM: ShippedConfig = ShippedConfig {
    file: "sim.json5",
    text: include_str!("../../config/secure/sim.json5"),
};
const SIM_CLIENT: ShippedConfig = ShippedConfig {
    file: "sim-client.json5",
    text: include_str!("../../config/secure/sim-client.json5"),
};
const CONTROLLER: ShippedConfig = ShippedConfig {
    file: "controller.json5",
    text: include_str!("../../config/secure/controller.json5"),
};
const OPERATOR: ShippedConfig = ShippedConfig {
    file: "operator.json5",
    text: include_str!("../../config/secure/operator.json5"),
};
const OBSERVER: ShippedConfig = ShippedConfig {
    file: "observer.json5",
    text: include_str!("../../config/secure/observer.json5"),
};
const ROUTER: ShippedConfig = ShippedConfig {
    file: "router.json5",
    text: include_str!("../../config/secure/router.json5"),
};

/// Every shipped configuration file.
pub const SHIPPED: [ShippedConfig; 6] = [SIM, SIM_CLIENT, CONTROLLER, OPERATOR, OBSERVER, ROUTER];

/// The shipped configuration of a node in `role` and Zenoh `mode` (`None`: the role's own):
/// the simulator is the hub as a peer (`sim.json5`) or a client of a router
/// (`sim-client.json5`); the router is always a router; the other roles are clients.
pub fn shipped_config(role: Role, mode: Option<Mode>) -> Result<ShippedConfig> {
    Ok(match (role, mode) {
        (Role::Sim, None | Some(Mode::Peer)) => SIM,
        (Role::Sim, Some(Mode::Client)) => SIM_CLIENT,
        (Role::Router, None | Some(Mode::Router)) => ROUTER,
        (Role::Controller, None | Some(Mode::Client)) => CONTROLLER,
        (Role::Operator, None | Some(Mode::Client)) => OPERATOR,
        (Role::Observer, None | Some(Mode::Client)) => OBSERVER,
        (role, mode) => {
            return Err(TransportError::Invalid(format!(
                "there is no secure configuration for a {role} in {} mode (the simulator runs as a \
                 peer or a client, a router as a router, the other roles as clients)",
                mode.map_or("its own", Mode::as_str)
            )));
        }
    })
}

/// Mutual TLS with access control: the shipped configuration of `role`, with the
/// certificates of `dir` (a directory written by `qloop certs`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Secure {
    /// The certificate directory.
    pub dir: PathBuf,
    /// The role of the node (which certificate it presents, which rules it enforces).
    pub role: Role,
}

impl Secure {
    /// The role's shipped configuration for `mode`, its file paths pointed into the directory;
    /// fails, naming the file, when the directory lacks one of them.
    pub fn config(&self, mode: Option<Mode>) -> Result<zenoh::Config> {
        let shipped = shipped_config(self.role, mode)?;
        let mut config = zenoh::Config::from_json5(shipped.text).map_err(|e| {
            TransportError::Zenoh(format!("shipped config/secure/{}: {e}", shipped.file))
        })?;
        for key in TLS_FILE_KEYS {
            let Some(named) = string_at(&config, key) else {
                continue;
            };
            let name = Path::new(&named).file_name().unwrap_or_default();
            let path = self.dir.join(name);
            if !path.is_file() {
                return Err(TransportError::Secure {
                    dir: self.dir.clone(),
                    reason: format!(
                        "{} is missing (make the certificates with `qloop certs --out {}`)",
                        name.to_string_lossy(),
                        self.dir.display()
                    ),
                });
            }
            let value = serde_json::to_string(&path.to_string_lossy())
                .map_err(|e| TransportError::Zenoh(e.to_string()))?;
            config
                .insert_json5(key, &value)
                .map_err(|e| TransportError::Zenoh(e.to_string()))?;
        }
        Ok(config)
    }
}

/// The string at `key`, if the configuration has one there.
pub(crate) fn string_at(config: &zenoh::Config, key: &str) -> Option<String> {
    config
        .get_json(key)
        .ok()
        .and_then(|json| serde_json::from_str::<Option<String>>(&json).ok())
        .flatten()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ZenohOptions, certs, free_loopback_port};
    use std::time::Duration;
    use zenoh::Wait;

    #[test]
    fn every_shipped_file_parses_and_only_the_hubs_enforce_access_control() {
        for shipped in SHIPPED {
            let config = zenoh::Config::from_json5(shipped.text)
                .unwrap_or_else(|e| panic!("{}: {e}", shipped.file));
            let acl = config.get_json("access_control/enabled").unwrap();
            let hub = matches!(shipped.file, "sim.json5" | "router.json5");
            assert_eq!(acl == "true", hub, "{}", shipped.file);
            if hub {
                assert_eq!(
                    config
                        .get_json("access_control/default_permission")
                        .unwrap(),
                    "\"deny\"",
                    "{}",
                    shipped.file
                );
            }
            assert_eq!(
                config.get_json("transport/link/protocols").unwrap(),
                "[\"tls\"]",
                "{}",
                shipped.file
            );
            assert_eq!(
                config.get_json("transport/link/tls/enable_mtls").unwrap(),
                "true"
            );
            for key in ["scouting/multicast/enabled", "scouting/gossip/enabled"] {
                assert_eq!(config.get_json(key).unwrap(), "false", "{}", shipped.file);
            }
            // Client roles listen nowhere.
            if !hub {
                assert_eq!(config.get_json("mode").unwrap(), "\"client\"");
                assert_eq!(config.get_json("listen/endpoints").unwrap(), "[]");
            }
        }
    }

    #[test]
    fn roles_and_modes_pick_their_files_and_a_missing_certificate_is_named() {
        let pick = |role, mode| shipped_config(role, mode).map(|s| s.file);
        assert_eq!(pick(Role::Sim, None).unwrap(), "sim.json5");
        assert_eq!(
            pick(Role::Sim, Some(Mode::Client)).unwrap(),
            "sim-client.json5"
        );
        assert_eq!(pick(Role::Observer, None).unwrap(), "observer.json5");
        assert_eq!(pick(Role::Router, None).unwrap(), "router.json5");
        assert!(pick(Role::Router, Some(Mode::Peer)).is_err());
        assert!(pick(Role::Controller, Some(Mode::Router)).is_err());
        assert!(pick(Role::Observer, Some(Mode::Peer)).is_err());
        let dir = std::env::temp_dir().join(format!("qloop-secure-empty-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let err = Secure {
            dir: dir.clone(),
            role: Role::Controller,
        }
        .config(None)
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("ca.pem is missing") && err.contains("qloop certs"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_client_with_a_certificate_of_the_ca_reaches_the_hub_and_one_without_cannot() {
        let dir = std::env::temp_dir().join(format!("qloop-secure-tls-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        certs::issue(&dir, &certs::CertRequest::default()).unwrap();
        let port = free_loopback_port().unwrap();
        let endpoint = format!("tls/127.0.0.1:{port}");
        let secure = |role| {
            Some(Secure {
                dir: dir.clone(),
                role,
            })
        };
        let hub = ZenohOptions {
            secure: secure(Role::Sim),
            listen: vec![endpoint.clone()],
            ..Default::default()
        }
        .open()
        .unwrap();
        let sub = hub
            .declare_subscriber("qloop/run/t/control")
            .wait()
            .unwrap();
        let controller = ZenohOptions {
            secure: secure(Role::Controller),
            connect: vec![endpoint.clone()],
            ..Default::default()
        }
        .open()
        .unwrap();
        let got = (0..50).find_map(|_| {
            controller
                .put("qloop/run/t/control", vec![5u8])
                .wait()
                .unwrap();
            sub.recv_timeout(Duration::from_millis(100)).ok().flatten()
        });
        assert!(got.is_some(), "no control over mutual TLS");
        // Plain TCP to the TLS port, and TLS that trusts the CA but presents no certificate.
        assert!(
            ZenohOptions::connecting(&format!("tcp/127.0.0.1:{port}"))
                .open()
                .is_err()
        );
        let ca = serde_json::to_string(&dir.join(certs::CA_CERT_FILE)).unwrap();
        let anonymous = zenoh::Config::from_json5(&format!(
            "{{ mode: 'client', connect: {{ endpoints: ['{endpoint}'] }}, \
             scouting: {{ multicast: {{ enabled: false }} }}, \
             transport: {{ link: {{ tls: {{ root_ca_certificate: {ca} }} }} }} }}"
        ))
        .unwrap();
        assert!(zenoh::open(anonymous).wait().is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
