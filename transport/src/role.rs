//! The roles a qloop node plays on the network. With mutual TLS a node's role is the common
//! name of its certificate (`qloop-<role>`), and the hub's access control grants by role.

use serde::{Deserialize, Serialize};

/// What a node is allowed to do on the network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Role {
    /// The simulator (or a lab bridge, or `qloop play`): the one authority of a run and, in the
    /// default topology, the hub every other node connects to.
    Sim,
    /// A controller: puts controls, shadow controls and its status.
    Controller,
    /// An operator: asks the simulator to swap controllers.
    Operator,
    /// An observer (`qloop record`, dashboards): reads, puts nothing.
    Observer,
    /// `qloop router`: the hub of the router topology.
    Router,
}

impl Role {
    /// Every role, in the order `qloop certs` writes them.
    pub const ALL: [Role; 5] = [
        Role::Sim,
        Role::Controller,
        Role::Operator,
        Role::Observer,
        Role::Router,
    ];

    /// The role's name: `sim`, `controller`, `operator`, `observer` or `router`.
    pub fn name(self) -> &'static str {
        match self {
            Role::Sim => "sim",
            Role::Controller => "controller",
            Role::Operator => "operator",
            Role::Observer => "observer",
            Role::Router => "router",
        }
    }

    /// The common name of the role's certificate, which the hub's access control matches:
    /// `qloop-<role>`.
    pub fn common_name(self) -> String {
        format!("qloop-{}", self.name())
    }

    /// Whether nodes of this role accept TLS connections (their certificate then names the
    /// hosts clients reach them at).
    pub fn serves(self) -> bool {
        matches!(self, Role::Sim | Role::Router)
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Role {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Role::ALL
            .into_iter()
            .find(|r| r.name() == s)
            .ok_or_else(|| {
                format!(
                    "unknown role {s:?} (expected sim, controller, operator, observer or router)"
                )
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_parse_from_their_names_and_name_their_certificates() {
        for role in Role::ALL {
            assert_eq!(role.name().parse::<Role>(), Ok(role));
            assert_eq!(role.common_name(), format!("qloop-{role}"));
        }
        assert!("admin".parse::<Role>().unwrap_err().contains("admin"));
        assert!(Role::Sim.serves() && Role::Router.serves() && !Role::Observer.serves());
    }
}
