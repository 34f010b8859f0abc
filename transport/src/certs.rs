//! Certificates for mutual TLS: a certificate authority and one certificate per [`Role`], with
//! the role as the common name (`qloop-<role>`), which the hub's access control matches. What
//! `qloop certs` writes.
//!
//! Layout of the directory: `ca.pem` (the CA certificate every node trusts), `ca-key.pem` (the
//! CA's key: keep it off the nodes), and `<role>.pem` / `<role>-key.pem` for each role. Keys are
//! ECDSA P-256 in PKCS#8 PEM, created with mode 0600. The certificates of the roles that accept
//! connections (sim, router) name `localhost`, `127.0.0.1` and the extra hosts asked for, so
//! that clients can verify them; the others are client certificates only. Controllers may also
//! get certificates of their own, `controller-<id>.pem` named `qloop-controller-<id>`.

use crate::Role;
use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose, SanType,
};
use std::io::Write;
use std::net::IpAddr;
use std::path::{Path, PathBuf};
use time::{Duration, OffsetDateTime};

/// The CA certificate's file name.
pub const CA_CERT_FILE: &str = "ca.pem";
/// The CA key's file name.
pub const CA_KEY_FILE: &str = "ca-key.pem";
/// Default validity of the role certificates, in days.
pub const DEFAULT_DAYS: u32 = 365;
/// Longest validity of a role certificate, in days; a new CA is valid this long.
pub const MAX_DAYS: u32 = 3650;

/// The certificate file of `role`: `<role>.pem`.
pub fn cert_file(role: Role) -> String {
    format!("{role}.pem")
}

/// The key file of `role`: `<role>-key.pem`.
pub fn key_file(role: Role) -> String {
    format!("{role}-key.pem")
}

/// The common name of the certificate of controller `id`: `qloop-controller-<id>`.
pub fn controller_common_name(id: &str) -> String {
    format!("{}-{id}", Role::Controller.common_name())
}

/// Checks a controller id for a certificate of its own: 1 to 64 letters, digits, '.', '_' or
/// '-' (a key chunk and a plain common name).
pub fn valid_controller_id(id: &str) -> Result<(), String> {
    if (1..=64).contains(&id.len())
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
    {
        Ok(())
    } else {
        Err(format!(
            "controller id {id:?} must be 1 to 64 letters, digits, '.', '_' or '-'"
        ))
    }
}

/// Errors making certificates.
#[derive(Debug, thiserror::Error)]
pub enum CertError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
    /// The validity is out of range.
    #[error("a validity of {days} days is outside 1..={MAX_DAYS}")]
    Validity {
        /// The days asked for.
        days: u32,
    },
    /// The existing CA to issue from is unusable.
    #[error("the CA in {dir}: {reason}")]
    Ca {
        /// Its directory.
        dir: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A controller id cannot name a certificate.
    #[error("{0}")]
    ControllerId(String),
    /// The certificate library failed.
    #[error("making a certificate: {0}")]
    Generate(#[from] rcgen::Error),
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> CertError + '_ {
    move |source| CertError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A host name or address a server certificate names (a subject alternative name).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ServerName {
    /// A DNS name, lower case.
    Dns(String),
    /// An IP address.
    Ip(IpAddr),
}

impl std::fmt::Display for ServerName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ServerName::Dns(name) => f.write_str(name),
            ServerName::Ip(ip) => write!(f, "{ip}"),
        }
    }
}

impl std::str::FromStr for ServerName {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if let Ok(ip) = s.parse::<IpAddr>() {
            return Ok(ServerName::Ip(ip));
        }
        let labels: Vec<&str> = s.split('.').collect();
        if labels.iter().all(|l| l.chars().all(|c| c.is_ascii_digit())) {
            return Err(format!("{s:?} is neither an IP address nor a host name"));
        }
        if s.len() > 253 {
            return Err(format!("host name {s:?} is longer than 253 characters"));
        }
        for label in labels {
            let valid = (1..=63).contains(&label.len())
                && label.chars().all(|c| c.is_ascii_alphanumeric() || c == '-')
                && !label.starts_with('-')
                && !label.ends_with('-');
            if !valid {
                return Err(format!(
                    "host name {s:?} has an invalid label {label:?} (1 to 63 letters, digits or \
                     '-', not at either end)"
                ));
            }
        }
        Ok(ServerName::Dns(s.to_ascii_lowercase()))
    }
}

/// What to issue.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CertRequest {
    /// Names the server certificates (sim, router) carry besides `localhost` and `127.0.0.1`.
    pub server_names: Vec<ServerName>,
    /// Validity of the role certificates, in days (1..=[`MAX_DAYS`]).
    pub days: u32,
    /// Issue from the CA in this directory (`ca.pem`, `ca-key.pem`) instead of making a new
    /// one: nodes that trust the old `ca.pem` accept the new certificates.
    pub ca: Option<PathBuf>,
    /// Controller ids that get a certificate of their own besides the role's:
    /// `controller-<id>.pem` with common name `qloop-controller-<id>` (for per-id rules at the
    /// hub).
    pub controller_ids: Vec<String>,
}

impl Default for CertRequest {
    fn default() -> Self {
        Self {
            server_names: Vec::new(),
            days: DEFAULT_DAYS,
            ca: None,
            controller_ids: Vec::new(),
        }
    }
}

/// What [`issue`] wrote.
#[derive(Clone, Debug)]
pub struct Issued {
    /// Every file written, in order.
    pub files: Vec<PathBuf>,
    /// Whether a new CA was made.
    pub new_ca: bool,
    /// When the role certificates expire.
    pub not_after: OffsetDateTime,
    /// The names the server certificates carry.
    pub server_names: Vec<ServerName>,
}

/// The CA that signs the role certificates.
struct Authority {
    issuer: Issuer<'static, KeyPair>,
    cert_pem: String,
    /// The key's PEM when the CA is new (to be written), `None` when it was read.
    new_key_pem: Option<String>,
}

fn distinguished_name(common_name: &str) -> DistinguishedName {
    let mut dn = DistinguishedName::new();
    dn.push(DnType::OrganizationName, "qloop");
    dn.push(DnType::CommonName, common_name);
    dn
}

fn new_authority(not_before: OffsetDateTime) -> Result<Authority, CertError> {
    let key = KeyPair::generate()?;
    let mut params = CertificateParams::default();
    params.distinguished_name = distinguished_name("qloop CA");
    params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    params.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    params.not_before = not_before;
    params.not_after = not_before + Duration::days(i64::from(MAX_DAYS));
    let cert = params.self_signed(&key)?;
    let new_key_pem = Some(key.serialize_pem());
    Ok(Authority {
        issuer: Issuer::new(params, key),
        cert_pem: cert.pem(),
        new_key_pem,
    })
}

fn existing_authority(dir: &Path, not_after: OffsetDateTime) -> Result<Authority, CertError> {
    let ca_error = |reason: String| CertError::Ca {
        dir: dir.to_path_buf(),
        reason,
    };
    let read = |name: &str| {
        let path = dir.join(name);
        std::fs::read_to_string(&path).map_err(io_error(&path))
    };
    let (cert_pem, key_pem) = (read(CA_CERT_FILE)?, read(CA_KEY_FILE)?);
    let (_, pem) = x509_parser::pem::parse_x509_pem(cert_pem.as_bytes())
        .map_err(|e| ca_error(format!("{CA_CERT_FILE} is not a PEM certificate: {e}")))?;
    let cert = pem
        .parse_x509()
        .map_err(|e| ca_error(format!("{CA_CERT_FILE} is not an X.509 certificate: {e}")))?;
    if !cert.is_ca() {
        return Err(ca_error(format!("{CA_CERT_FILE} is not a CA certificate")));
    }
    let expires = cert.validity().not_after.timestamp();
    if expires < not_after.unix_timestamp() {
        let left = (expires - OffsetDateTime::now_utc().unix_timestamp() + 86_399) / 86_400;
        return Err(ca_error(format!(
            "{CA_CERT_FILE} expires in {left} days, before certificates valid that long would; \
             ask for fewer days or make a new CA"
        )));
    }
    let key = KeyPair::from_pem(&key_pem)
        .map_err(|e| ca_error(format!("{CA_KEY_FILE} is not a private key: {e}")))?;
    let issuer = Issuer::from_ca_cert_pem(&cert_pem, key)
        .map_err(|e| ca_error(format!("{CA_CERT_FILE} and {CA_KEY_FILE}: {e}")))?;
    Ok(Authority {
        issuer,
        cert_pem,
        new_key_pem: None,
    })
}

/// Writes `contents` to `path`, replacing any file there; `private` files are created with
/// mode 0600 (on Unix) before any byte is written.
fn write_file(path: &Path, contents: &str, private: bool) -> Result<(), CertError> {
    match std::fs::remove_file(path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(io_error(path)(e)),
    }
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(if private { 0o600 } else { 0o644 });
    }
    #[cfg(not(unix))]
    let _ = private;
    let mut file = options.open(path).map_err(io_error(path))?;
    file.write_all(contents.as_bytes())
        .and_then(|()| file.sync_all())
        .map_err(io_error(path))
}

/// A leaf certificate's parameters: a client certificate, also a server one naming `names`
/// when `serves`.
fn leaf_params(
    common_name: &str,
    serves: bool,
    names: &[ServerName],
    not_before: OffsetDateTime,
    not_after: OffsetDateTime,
) -> Result<CertificateParams, CertError> {
    let mut params = CertificateParams::default();
    params.distinguished_name = distinguished_name(common_name);
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
    if serves {
        params
            .extended_key_usages
            .push(ExtendedKeyUsagePurpose::ServerAuth);
        for name in names {
            params.subject_alt_names.push(match name {
                ServerName::Dns(dns) => SanType::DnsName(dns.as_str().try_into()?),
                ServerName::Ip(ip) => SanType::IpAddress(*ip),
            });
        }
    }
    params.use_authority_key_identifier_extension = true;
    params.not_before = not_before;
    params.not_after = not_after;
    Ok(params)
}

/// Writes a CA (unless `request.ca` names one), a certificate and key per role and per
/// requested controller id into `dir`, creating it (mode 0700) if needed and replacing the
/// files of the same names.
pub fn issue(dir: &Path, request: &CertRequest) -> Result<Issued, CertError> {
    if !(1..=MAX_DAYS).contains(&request.days) {
        return Err(CertError::Validity { days: request.days });
    }
    for id in &request.controller_ids {
        valid_controller_id(id).map_err(CertError::ControllerId)?;
    }
    // A little slack for clocks a few minutes apart.
    let not_before = OffsetDateTime::now_utc() - Duration::minutes(5);
    let not_after = not_before + Duration::days(i64::from(request.days));
    let authority = match &request.ca {
        Some(ca_dir) => existing_authority(ca_dir, not_after)?,
        None => new_authority(not_before)?,
    };
    if !dir.exists() {
        let mut builder = std::fs::DirBuilder::new();
        builder.recursive(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::DirBuilderExt;
            builder.mode(0o700);
        }
        builder.create(dir).map_err(io_error(dir))?;
    }
    let mut names = vec![
        ServerName::Dns("localhost".into()),
        ServerName::Ip(IpAddr::from([127, 0, 0, 1])),
    ];
    for name in &request.server_names {
        if !names.contains(name) {
            names.push(name.clone());
        }
    }
    let mut files = Vec::new();
    let mut write = |name: &str, contents: &str, private: bool| {
        let path = dir.join(name);
        write_file(&path, contents, private)?;
        files.push(path);
        Ok::<(), CertError>(())
    };
    let same_ca_dir = request.ca.as_ref().is_some_and(
        |ca| matches!((ca.canonicalize(), dir.canonicalize()), (Ok(a), Ok(b)) if a == b),
    );
    if !same_ca_dir {
        write(CA_CERT_FILE, &authority.cert_pem, false)?;
    }
    if let Some(key_pem) = &authority.new_key_pem {
        write(CA_KEY_FILE, key_pem, true)?;
    }
    let leaves = Role::ALL
        .into_iter()
        .map(|role| (role.common_name(), role.serves(), role.name().to_string()))
        .chain(request.controller_ids.iter().map(|id| {
            let name = format!("{}-{id}", Role::Controller.name());
            (controller_common_name(id), false, name)
        }));
    for (common_name, serves, file) in leaves {
        let key = KeyPair::generate()?;
        let cert = leaf_params(&common_name, serves, &names, not_before, not_after)?
            .signed_by(&key, &authority.issuer)?;
        write(&format!("{file}.pem"), &cert.pem(), false)?;
        write(&format!("{file}-key.pem"), &key.serialize_pem(), true)?;
    }
    tracing::debug!(dir = %dir.display(), files = files.len(), "certificates written");
    Ok(Issued {
        files,
        new_ca: authority.new_key_pem.is_some(),
        not_after,
        server_names: names,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use x509_parser::extensions::GeneralName;

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("qloop-certs-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        dir
    }

    fn parsed(dir: &Path, name: &str) -> Vec<u8> {
        let text = std::fs::read(dir.join(name)).unwrap();
        let (_, pem) = x509_parser::pem::parse_x509_pem(&text).unwrap();
        pem.contents
    }

    #[test]
    fn every_role_gets_a_certificate_named_by_its_role_and_a_private_key() {
        let dir = temp_dir("roles");
        let request = CertRequest {
            server_names: vec!["sim.lab.example".parse().unwrap()],
            controller_ids: vec!["paqs".into()],
            ..Default::default()
        };
        let issued = issue(&dir, &request).unwrap();
        assert!(issued.new_ca);
        assert_eq!(issued.files.len(), 2 + 2 * (Role::ALL.len() + 1));
        let der = parsed(&dir, "controller-paqs.pem");
        let (_, cert) = x509_parser::parse_x509_certificate(&der).unwrap();
        let cn = cert.subject().iter_common_name().next().unwrap();
        assert_eq!(cn.as_str().unwrap(), "qloop-controller-paqs");
        for role in Role::ALL {
            let der = parsed(&dir, &cert_file(role));
            let (_, cert) = x509_parser::parse_x509_certificate(&der).unwrap();
            let cn: Vec<&str> = cert
                .subject()
                .iter_common_name()
                .filter_map(|a| a.as_str().ok())
                .collect();
            assert_eq!(cn, [role.common_name()]);
            assert!(!cert.is_ca());
            let eku = cert.extended_key_usage().unwrap().unwrap().value;
            assert!(eku.client_auth);
            assert_eq!(eku.server_auth, role.serves(), "{role}");
            let sans: Vec<String> = cert
                .subject_alternative_name()
                .unwrap()
                .map(|s| {
                    s.value
                        .general_names
                        .iter()
                        .map(|n| match n {
                            GeneralName::DNSName(d) => d.to_string(),
                            GeneralName::IPAddress(ip) => format!("{ip:?}"),
                            other => format!("{other:?}"),
                        })
                        .collect()
                })
                .unwrap_or_default();
            if role.serves() {
                assert_eq!(sans, ["localhost", "[127, 0, 0, 1]", "sim.lab.example"]);
            } else {
                assert!(sans.is_empty(), "{role}: {sans:?}");
            }
            let days = (cert.validity().not_after.timestamp()
                - cert.validity().not_before.timestamp())
                / 86_400;
            assert_eq!(days, i64::from(DEFAULT_DAYS));
            #[cfg(unix)]
            {
                use std::os::unix::fs::PermissionsExt;
                let mode = std::fs::metadata(dir.join(key_file(role)))
                    .unwrap()
                    .permissions()
                    .mode();
                assert_eq!(mode & 0o777, 0o600, "{role} key");
            }
        }
        let ca_der = parsed(&dir, CA_CERT_FILE);
        let (_, ca) = x509_parser::parse_x509_certificate(&ca_der).unwrap();
        assert!(ca.is_ca());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn an_existing_ca_issues_new_certificates_and_keeps_its_key_out_of_the_new_directory() {
        let (ca_dir, out) = (temp_dir("ca"), temp_dir("from-ca"));
        issue(&ca_dir, &CertRequest::default()).unwrap();
        let request = CertRequest {
            ca: Some(ca_dir.clone()),
            days: 30,
            ..Default::default()
        };
        let issued = issue(&out, &request).unwrap();
        assert!(!issued.new_ca);
        assert_eq!(
            std::fs::read(out.join(CA_CERT_FILE)).unwrap(),
            std::fs::read(ca_dir.join(CA_CERT_FILE)).unwrap()
        );
        assert!(!out.join(CA_KEY_FILE).exists());
        // The new certificate names the old CA as its issuer.
        let der = parsed(&out, &cert_file(Role::Controller));
        let (_, cert) = x509_parser::parse_x509_certificate(&der).unwrap();
        let ca_der = parsed(&ca_dir, CA_CERT_FILE);
        let (_, ca) = x509_parser::parse_x509_certificate(&ca_der).unwrap();
        assert!(cert.verify_signature(Some(ca.public_key())).is_ok());
        // A directory without a CA is refused; so is a CA that expires before the certificates
        // would (here one valid for 10 days, asked for 30).
        let no_ca = CertRequest {
            ca: Some(out.clone()),
            ..request.clone()
        };
        assert!(matches!(issue(&out, &no_ca), Err(CertError::Io { .. })));
        let key = KeyPair::generate().unwrap();
        let mut params = CertificateParams::default();
        params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        params.not_after = OffsetDateTime::now_utc() + Duration::days(10);
        let cert_pem = params.self_signed(&key).unwrap().pem();
        std::fs::write(ca_dir.join(CA_CERT_FILE), cert_pem).unwrap();
        std::fs::write(ca_dir.join(CA_KEY_FILE), key.serialize_pem()).unwrap();
        let err = issue(&out, &request).unwrap_err().to_string();
        assert!(err.contains("expires in 10 days"), "{err}");
        std::fs::remove_dir_all(&ca_dir).ok();
        std::fs::remove_dir_all(&out).ok();
    }

    #[test]
    fn server_names_and_validity_are_checked() {
        assert_eq!(
            "Sim-1.Lab".parse::<ServerName>(),
            Ok(ServerName::Dns("sim-1.lab".into()))
        );
        assert_eq!(
            "192.0.2.7".parse::<ServerName>(),
            Ok(ServerName::Ip(IpAddr::from([192, 0, 2, 7])))
        );
        assert!("::1".parse::<ServerName>().is_ok());
        for bad in ["", "a..b", "-a", "a b", "999.1.1.1", "*.lab", "x_y"] {
            assert!(bad.parse::<ServerName>().is_err(), "{bad:?}");
        }
        assert!(valid_controller_id("gru-2").is_ok());
        assert!(valid_controller_id("a/b").is_err() && valid_controller_id("").is_err());
        let dir = temp_dir("days");
        let bad_id = CertRequest {
            controller_ids: vec!["x y".into()],
            ..Default::default()
        };
        assert!(matches!(
            issue(&dir, &bad_id),
            Err(CertError::ControllerId(_))
        ));
        for days in [0, MAX_DAYS + 1] {
            let request = CertRequest {
                days,
                ..Default::default()
            };
            assert!(matches!(
                issue(&dir, &request),
                Err(CertError::Validity { .. })
            ));
        }
        assert!(!dir.exists());
    }
}
