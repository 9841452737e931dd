//! Remote trust for the Zenoh transport (docs/protocol.md §10, "Over the network"): TLS with
//! mutual authentication and access control, so that only the named controller and plant can
//! publish on a loop's keys.
//!
//! Over the network the shared-memory permission boundary of the iceoryx2 transport is gone, and
//! the sender identity a Zenoh sample carries (its attachment) is only as trustworthy as the link
//! it came over. [`zenoh_secure_config`] extends a base Zenoh configuration (the transport's, with
//! its `tls/HOST:PORT` endpoints) with:
//!
//! - **TLS, both ways authenticated**: every link presents a certificate signed by the loop's
//!   certificate authority (`root_ca_certificate`, `enable_mtls`), listening and connecting alike;
//!   a peer without one does not get a session. Plaintext endpoints are refused (they would bypass
//!   the authentication), and so is a base configuration that still scouts by multicast.
//! - **Access control** (Zenoh's ACL, `default_permission: deny`): the subjects are the
//!   certificates' common names. From a controller (`controllers`) a process accepts puts on
//!   `madrpc/<loop>/actuation` and `…/controller_hello` only, from a plant (`plants`) puts on
//!   `…/measurement` and `…/plant_hello` only, and it sends each only what its role reads; both
//!   may declare subscribers, queryables and liveliness on `madrpc/<loop>/**` and query and reply
//!   there; an operator (`operators`, `madrpc ctl`) may only query `…/command` and get its reply.
//!   Anything else — another common name, another loop's keys, a plant publishing actuations — is
//!   dropped by the receiving process's Zenoh session before the loop sees it.
//!
//! Certificates: `examples/zenoh-tls-certs.sh` (openssl) makes a CA and one key and certificate
//! per name, the name as common name.

use std::fmt;
use std::path::{Path, PathBuf};

use crate::LoopName;

/// Largest certificate or key file accepted (PEM; a chain of a few certificates is < 16 KiB).
pub const MAX_PEM_BYTES: u64 = 64 * 1024;

/// Longest common name accepted (X.509's upper bound for `CN`).
pub const MAX_COMMON_NAME_LEN: usize = 64;

/// This process's TLS identity and the authority it trusts (PEM files).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ZenohTls {
    /// The certificate authority that signed every peer's certificate of the loop.
    pub ca: PathBuf,
    /// This process's certificate (its common name is its name in the access rules).
    pub cert: PathBuf,
    /// This process's private key.
    pub key: PathBuf,
    /// Check, when connecting to `tls/HOST:PORT`, that the listener's certificate names `HOST`
    /// (default on; off only for certificates without the right subject alternative names).
    pub verify_name: bool,
}

/// Who may do what on one loop's keys: certificate common names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LoopAcl {
    pub loop_name: LoopName,
    /// Controllers allowed to answer (more than one: a standby that may take over, §5a).
    pub controllers: Vec<String>,
    /// Plants allowed to publish measurements.
    pub plants: Vec<String>,
    /// Operators allowed to send live commands (`madrpc ctl`, §11); may be empty.
    pub operators: Vec<String>,
}

/// Why a secure configuration was refused; each names the field and the rule.
#[derive(Debug)]
pub enum SecureConfigError {
    /// A certificate or key file cannot be read, is too large, or is not PEM.
    File { field: &'static str, path: PathBuf, rule: String },
    /// A common name is empty, too long or has control characters.
    CommonName { field: &'static str, name: String, rule: &'static str },
    /// No controller or no plant is named.
    NoSubject { field: &'static str },
    /// The base configuration has a non-TLS endpoint.
    PlaintextEndpoint { field: &'static str, endpoint: String },
    /// The base configuration scouts by multicast.
    MulticastScouting,
    /// Zenoh refused a key of the configuration.
    Zenoh { key: &'static str, detail: String },
}

impl fmt::Display for SecureConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SecureConfigError::File { field, path, rule } => write!(f, "zenoh TLS: `{field}` ({}): {rule}", path.display()),
            SecureConfigError::CommonName { field, name, rule } => write!(f, "zenoh TLS: `{field}` common name {name:?}: {rule}"),
            SecureConfigError::NoSubject { field } => write!(f, "zenoh TLS: `{field}` must name at least one certificate common name"),
            SecureConfigError::PlaintextEndpoint { field, endpoint } => write!(
                f,
                "zenoh TLS: `{field}` endpoint {endpoint:?} is not `tls/HOST:PORT`: a plaintext endpoint would bypass the authentication"
            ),
            SecureConfigError::MulticastScouting => write!(f, "zenoh TLS: multicast scouting must be off (explicit endpoints only)"),
            SecureConfigError::Zenoh { key, detail } => write!(f, "zenoh TLS: zenoh refused `{key}`: {detail}"),
        }
    }
}

impl std::error::Error for SecureConfigError {}

/// Check that `path` is a readable PEM file of bounded size (Zenoh reads it again itself).
fn check_pem(field: &'static str, path: &Path) -> Result<(), SecureConfigError> {
    let err = |rule: String| SecureConfigError::File { field, path: path.to_path_buf(), rule };
    let meta = std::fs::metadata(path).map_err(|e| err(format!("cannot be read: {e}")))?;
    if !meta.is_file() {
        return Err(err("is not a file".into()));
    }
    if meta.len() > MAX_PEM_BYTES {
        return Err(err(format!("is {} bytes, more than {MAX_PEM_BYTES}", meta.len())));
    }
    let text = std::fs::read(path).map_err(|e| err(format!("cannot be read: {e}")))?;
    if !text.windows(11).any(|w| w == b"-----BEGIN ") {
        return Err(err("is not PEM (no `-----BEGIN ` line)".into()));
    }
    Ok(())
}

fn check_common_names(field: &'static str, names: &[String], required: bool) -> Result<(), SecureConfigError> {
    if required && names.is_empty() {
        return Err(SecureConfigError::NoSubject { field });
    }
    for name in names {
        let rule = if name.trim().is_empty() {
            Some("must not be empty")
        } else if name.len() > MAX_COMMON_NAME_LEN {
            Some("longer than 64 bytes")
        } else if name.chars().any(char::is_control) {
            Some("must not contain control characters")
        } else {
            None
        };
        if let Some(rule) = rule {
            return Err(SecureConfigError::CommonName { field, name: name.clone(), rule });
        }
    }
    Ok(())
}

/// Every string in a JSON value (the endpoint lists may be plain or per mode).
fn json_strings(value: &serde_json::Value, out: &mut Vec<String>) {
    match value {
        serde_json::Value::String(s) => out.push(s.clone()),
        serde_json::Value::Array(a) => a.iter().for_each(|v| json_strings(v, out)),
        serde_json::Value::Object(o) => o.values().for_each(|v| json_strings(v, out)),
        _ => {}
    }
}

fn endpoints(config: &zenoh::Config, key: &'static str) -> Result<Vec<String>, SecureConfigError> {
    let json = config.get_json(key).map_err(|e| SecureConfigError::Zenoh { key, detail: e.to_string() })?;
    let value: serde_json::Value = serde_json::from_str(&json).map_err(|e| SecureConfigError::Zenoh { key, detail: e.to_string() })?;
    let mut out = Vec::new();
    json_strings(&value, &mut out);
    Ok(out)
}

/// A JSON string literal.
fn quoted(s: &str) -> String {
    serde_json::Value::String(s.to_string()).to_string()
}

fn path_literal(p: &Path) -> String {
    quoted(&p.to_string_lossy())
}

/// The keys of one loop on Zenoh (docs/protocol.md §12).
struct LoopKeys {
    all: String,
    measurement: String,
    plant_hello: String,
    actuation: String,
    controller_hello: String,
    command: String,
}

impl LoopKeys {
    fn of(loop_name: &LoopName) -> LoopKeys {
        let k = |s: &str| format!("madrpc/{}/{s}", loop_name.as_str());
        LoopKeys {
            all: k("**"),
            measurement: k("measurement"),
            plant_hello: k("plant_hello"),
            actuation: k("actuation"),
            controller_hello: k("controller_hello"),
            command: k("command"),
        }
    }
}

/// The `access_control` section for `acl` (JSON).
pub fn access_control_json(acl: &LoopAcl) -> serde_json::Value {
    use serde_json::json;
    let k = LoopKeys::of(&acl.loop_name);
    let declarations = ["declare_subscriber", "declare_queryable", "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"];
    let mut subjects = vec![
        json!({ "id": "controllers", "cert_common_names": acl.controllers }),
        json!({ "id": "plants", "cert_common_names": acl.plants }),
    ];
    let mut policies = vec![
        json!({ "id": "controller", "subjects": ["controllers"],
                "rules": ["puts-from-controller", "puts-to-controller", "declarations", "queries"] }),
        json!({ "id": "plant", "subjects": ["plants"],
                "rules": ["puts-from-plant", "puts-to-plant", "declarations", "queries"] }),
    ];
    if !acl.operators.is_empty() {
        subjects.push(json!({ "id": "operators", "cert_common_names": acl.operators }));
        policies.push(json!({ "id": "operator", "subjects": ["operators"],
                              "rules": ["commands-from-operator", "replies-to-operator", "operator-declarations"] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": [
            // ingress: what a process takes from a peer of the subject; egress: what it sends it
            { "id": "puts-from-controller", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
              "key_exprs": [k.actuation, k.controller_hello] },
            { "id": "puts-to-controller", "messages": ["put"], "flows": ["egress"], "permission": "allow",
              "key_exprs": [k.measurement, k.plant_hello] },
            { "id": "puts-from-plant", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
              "key_exprs": [k.measurement, k.plant_hello] },
            { "id": "puts-to-plant", "messages": ["put"], "flows": ["egress"], "permission": "allow",
              "key_exprs": [k.actuation, k.controller_hello] },
            { "id": "declarations", "messages": declarations, "flows": ["ingress", "egress"], "permission": "allow",
              "key_exprs": [k.all] },
            { "id": "queries", "messages": ["query", "reply"], "flows": ["ingress", "egress"], "permission": "allow",
              "key_exprs": [k.all] },
            { "id": "commands-from-operator", "messages": ["query"], "flows": ["ingress"], "permission": "allow",
              "key_exprs": [k.command] },
            { "id": "replies-to-operator", "messages": ["reply"], "flows": ["egress"], "permission": "allow",
              "key_exprs": [k.command] },
            { "id": "operator-declarations", "messages": declarations, "flows": ["ingress", "egress"], "permission": "allow",
              "key_exprs": [k.command] },
        ],
        "subjects": subjects,
        "policies": policies,
    })
}

/// `base` (a peer configuration with `tls/HOST:PORT` endpoints and multicast scouting off) with
/// mutual TLS from `tls` and the access rules of `acl`.
pub fn zenoh_secure_config(mut base: zenoh::Config, tls: &ZenohTls, acl: &LoopAcl) -> Result<zenoh::Config, SecureConfigError> {
    check_pem("ca", &tls.ca)?;
    check_pem("cert", &tls.cert)?;
    check_pem("key", &tls.key)?;
    check_common_names("controllers", &acl.controllers, true)?;
    check_common_names("plants", &acl.plants, true)?;
    check_common_names("operators", &acl.operators, false)?;
    for (field, key) in [("listen", "listen/endpoints"), ("connect", "connect/endpoints")] {
        if let Some(endpoint) = endpoints(&base, key)?.into_iter().find(|e| !e.starts_with("tls/")) {
            return Err(SecureConfigError::PlaintextEndpoint { field, endpoint });
        }
    }
    let multicast = base
        .get_json("scouting/multicast/enabled")
        .map_err(|e| SecureConfigError::Zenoh { key: "scouting/multicast/enabled", detail: e.to_string() })?;
    if multicast.trim() != "false" {
        return Err(SecureConfigError::MulticastScouting);
    }
    let mut set = |key: &'static str, value: String| {
        base.insert_json5(key, &value).map_err(|e| SecureConfigError::Zenoh { key, detail: e.to_string() })
    };
    set("transport/link/tls/root_ca_certificate", path_literal(&tls.ca))?;
    set("transport/link/tls/listen_certificate", path_literal(&tls.cert))?;
    set("transport/link/tls/listen_private_key", path_literal(&tls.key))?;
    set("transport/link/tls/connect_certificate", path_literal(&tls.cert))?;
    set("transport/link/tls/connect_private_key", path_literal(&tls.key))?;
    set("transport/link/tls/enable_mtls", "true".into())?;
    set("transport/link/tls/verify_name_on_connect", tls.verify_name.to_string())?;
    // a link whose certificate expires is closed, not kept
    set("transport/link/tls/close_link_on_expiration", "true".into())?;
    set("access_control", access_control_json(acl).to_string())?;
    Ok(base)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn acl() -> LoopAcl {
        LoopAcl {
            loop_name: LoopName::new("demo").unwrap(),
            controllers: vec!["ctl-a".into()],
            plants: vec!["plant-a".into()],
            operators: vec![],
        }
    }

    fn rule<'a>(acl: &'a serde_json::Value, id: &str) -> &'a serde_json::Value {
        acl["rules"].as_array().unwrap().iter().find(|r| r["id"] == id).unwrap_or_else(|| panic!("rule {id}"))
    }

    fn keys(rule: &serde_json::Value) -> Vec<&str> {
        rule["key_exprs"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect()
    }

    #[test]
    fn a_controller_may_put_only_actuations_and_its_hello_and_a_plant_only_measurements_and_its_hello() {
        let j = access_control_json(&acl());
        assert_eq!(j["default_permission"], "deny");
        assert_eq!(keys(rule(&j, "puts-from-controller")), ["madrpc/demo/actuation", "madrpc/demo/controller_hello"]);
        assert_eq!(keys(rule(&j, "puts-from-plant")), ["madrpc/demo/measurement", "madrpc/demo/plant_hello"]);
        assert_eq!(rule(&j, "puts-from-controller")["flows"], serde_json::json!(["ingress"]));
        let policies = j["policies"].as_array().unwrap();
        let controller = policies.iter().find(|p| p["id"] == "controller").unwrap();
        assert!(!controller["rules"].as_array().unwrap().iter().any(|r| r == "puts-from-plant"));
        let subjects = j["subjects"].as_array().unwrap();
        assert_eq!(subjects.len(), 2, "no operator subject without operators");
        assert_eq!(subjects[0]["cert_common_names"], serde_json::json!(["ctl-a"]));
        // every rule a policy names exists, and zenoh parses the section
        for p in policies {
            for r in p["rules"].as_array().unwrap() {
                rule(&j, r.as_str().unwrap());
            }
        }
        let mut c = zenoh::Config::default();
        c.insert_json5("access_control", &j.to_string()).expect("zenoh parses the ACL section");
    }

    #[test]
    fn bad_common_names_and_missing_subjects_are_refused_by_field() {
        let e = check_common_names("plants", &[], true).unwrap_err();
        assert!(e.to_string().contains("`plants`"), "{e}");
        let e = check_common_names("controllers", &["a\nb".into()], true).unwrap_err();
        assert!(e.to_string().contains("`controllers`") && e.to_string().contains("control characters"), "{e}");
        let e = check_common_names("operators", &["x".repeat(65)], false).unwrap_err();
        assert!(e.to_string().contains("longer than 64"), "{e}");
        check_common_names("operators", &[], false).unwrap();
    }

    #[test]
    fn files_that_are_missing_too_large_or_not_pem_are_refused_by_field() {
        let dir = std::env::temp_dir().join(format!("madrpc-zenoh-secure-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let e = check_pem("ca", &dir.join("absent.pem")).unwrap_err();
        assert!(e.to_string().contains("`ca`") && e.to_string().contains("cannot be read"), "{e}");
        std::fs::write(dir.join("big.pem"), vec![b'x'; MAX_PEM_BYTES as usize + 1]).unwrap();
        let e = check_pem("key", &dir.join("big.pem")).unwrap_err();
        assert!(e.to_string().contains("more than 65536"), "{e}");
        std::fs::write(dir.join("text.pem"), b"not a certificate").unwrap();
        let e = check_pem("cert", &dir.join("text.pem")).unwrap_err();
        assert!(e.to_string().contains("not PEM"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
