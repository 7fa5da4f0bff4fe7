//! `lidar-ins pki`: the fleet's certificate authority and one certificate per identity (a
//! process of a vehicle, the map server, the fleet tool, a router). The certificate's common
//! name is the identity Zenoh's access control judges (`deploy/*/acl.json5`); the CA is the
//! only issuer a TLS link trusts (`[zenoh.tls] root_ca`).

use anyhow::{Context as _, Result};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use std::path::{Path, PathBuf};

/// Who gets a certificate (`deploy/pki/identities.toml`).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Identities {
    /// Days a certificate is valid from its issue.
    pub validity_days: u32,
    #[serde(rename = "identity")]
    pub identities: Vec<Identity>,
}

/// One identity: its common name and, for a process that listens (a router), the addresses
/// and host names its clients connect to (checked against the certificate on connect).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Identity {
    pub name: String,
    #[serde(default)]
    pub addresses: Vec<String>,
}

impl Identity {
    pub fn new(name: &str, addresses: &[&str]) -> Identity {
        Identity {
            name: name.into(),
            addresses: addresses.iter().map(|a| a.to_string()).collect(),
        }
    }
}

impl Identities {
    pub fn load(path: &Path) -> Result<Identities> {
        let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
        let ids: Identities = toml::from_str(&text).with_context(|| path.display().to_string())?;
        for id in &ids.identities {
            crate::msg::keys::Name::new(&id.name)
                .map_err(|e| anyhow::anyhow!("{}: identity: {e}", path.display()))?;
        }
        Ok(ids)
    }
}

/// What `issue` wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Issued {
    /// The CA was created now (not found in the directory).
    pub new_ca: bool,
    /// Identities given a certificate now; those with one already were kept.
    pub issued: Vec<String>,
}

/// `lidar-ins pki`: issue what `identities` lists into `out`; a line saying what was done.
pub fn command(identities: &Path, out: &Path) -> Result<String> {
    let r = issue(out, &Identities::load(identities)?)?;
    let ca = if r.new_ca { "a new CA" } else { "its CA" };
    Ok(format!(
        "pki: {} in {} ({ca}): {}",
        r.issued.len(),
        out.display(),
        r.issued.join(", ")
    ))
}

/// Issue a certificate to every identity without one in `out` (`<name>.pem`, `<name>.key`),
/// signed by the CA in `out` (`ca.pem`, `ca.key`), which is created when absent.
pub fn issue(out: &Path, ids: &Identities) -> Result<Issued> {
    std::fs::create_dir_all(out).with_context(|| out.display().to_string())?;
    let (ca, new_ca) = load_or_create_ca(out, ids.validity_days)?;
    let mut issued = Vec::new();
    for id in &ids.identities {
        let cert = out.join(format!("{}.pem", id.name));
        if cert.exists() {
            continue;
        }
        let (cert_pem, key_pem) = leaf(&ca, id, ids.validity_days)?;
        write_secret(&out.join(format!("{}.key", id.name)), &key_pem)?;
        std::fs::write(&cert, cert_pem).with_context(|| cert.display().to_string())?;
        issued.push(id.name.clone());
    }
    Ok(Issued { new_ca, issued })
}

fn validity(days: u32) -> (time::OffsetDateTime, time::OffsetDateTime) {
    let now = time::OffsetDateTime::now_utc();
    // a day of slack before now: clocks of the fleet's computers disagree a little
    (
        now - time::Duration::days(1),
        now + time::Duration::days(days.into()),
    )
}

fn load_or_create_ca(out: &Path, days: u32) -> Result<(Issuer<'static, KeyPair>, bool)> {
    let (cert, key) = (out.join("ca.pem"), out.join("ca.key"));
    if cert.exists() {
        let read =
            |p: &PathBuf| std::fs::read_to_string(p).with_context(|| p.display().to_string());
        let kp = KeyPair::from_pem(&read(&key)?).with_context(|| key.display().to_string())?;
        let issuer = Issuer::from_ca_cert_pem(&read(&cert)?, kp)
            .with_context(|| cert.display().to_string())?;
        return Ok((issuer, false));
    }
    let mut p = CertificateParams::new(Vec::<String>::new())?;
    p.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    p.distinguished_name
        .push(DnType::CommonName, "lidar-ins fleet CA");
    p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    (p.not_before, p.not_after) = validity(days.saturating_mul(10));
    let kp = KeyPair::generate()?;
    let c = p.self_signed(&kp)?;
    write_secret(&key, &kp.serialize_pem())?;
    std::fs::write(&cert, c.pem()).with_context(|| cert.display().to_string())?;
    Ok((Issuer::new(p, kp), true))
}

/// A certificate for `id` (server and client use: a process both listens and connects).
fn leaf(ca: &Issuer<'static, KeyPair>, id: &Identity, days: u32) -> Result<(String, String)> {
    let mut sans = vec![id.name.clone()];
    sans.extend(id.addresses.iter().cloned());
    let mut p = CertificateParams::new(sans).with_context(|| format!("identity {}", id.name))?;
    p.distinguished_name
        .push(DnType::CommonName, id.name.as_str());
    p.use_authority_key_identifier_extension = true;
    p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    p.extended_key_usages = vec![
        ExtendedKeyUsagePurpose::ServerAuth,
        ExtendedKeyUsagePurpose::ClientAuth,
    ];
    (p.not_before, p.not_after) = validity(days);
    let kp = KeyPair::generate()?;
    let c = p.signed_by(&kp, ca)?;
    Ok((c.pem(), kp.serialize_pem()))
}

/// A private key: readable by its owner only.
fn write_secret(path: &Path, pem: &str) -> Result<()> {
    use std::io::Write as _;
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut o, 0o600);
    let mut f = o.open(path).with_context(|| path.display().to_string())?;
    f.write_all(pem.as_bytes())
        .with_context(|| path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ca_is_kept_and_only_new_identities_are_issued() {
        let dir = tempfile::tempdir().unwrap();
        let mut ids = Identities {
            validity_days: 30,
            identities: vec![Identity::new("car1.router", &["127.0.0.1", "localhost"])],
        };
        let a = issue(dir.path(), &ids).unwrap();
        assert!(a.new_ca && a.issued == ["car1.router"]);
        let ca = std::fs::read_to_string(dir.path().join("ca.pem")).unwrap();
        ids.identities.push(Identity::new("car1.fusion", &[]));
        let b = issue(dir.path(), &ids).unwrap();
        assert!(!b.new_ca && b.issued == ["car1.fusion"]);
        assert_eq!(
            std::fs::read_to_string(dir.path().join("ca.pem")).unwrap(),
            ca
        );
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            let m = std::fs::metadata(dir.path().join("car1.fusion.key")).unwrap();
            assert_eq!(m.permissions().mode() & 0o777, 0o600);
        }
    }

    #[test]
    fn the_deploy_identities_load() {
        let p = concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/pki/identities.toml");
        let ids = Identities::load(Path::new(p)).unwrap();
        for n in [
            "car1.router",
            "fleet.router",
            "fleet.map-server",
            "fleet.fleet-tool",
        ] {
            assert!(ids.identities.iter().any(|i| i.name == n), "{n}");
        }
    }
}
