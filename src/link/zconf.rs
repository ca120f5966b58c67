//! The zenoh configuration: the link settings first, then an optional json5 file merged over
//! them key by key (TLS, mutual TLS, access control, anything else zenoh knows).

use std::path::Path;

use serde_json::{Value, json};

use crate::link::LinkError;

/// What both ends of the link (the robot and the UAV bench tool) set.
#[derive(Debug, Clone)]
pub struct ZenohSettings<'a> {
    /// "peer" or "client".
    pub mode: &'a str,
    pub listen: &'a [String],
    pub connect: &'a [String],
    /// Multicast scouting and gossip (off unless asked for: UDP multicast over WiFi is
    /// unreliable and would connect to anything on the LAN).
    pub multicast_scouting: bool,
    /// Gossip scouting alone (also on with multicast scouting): how rmw_zenoh's peers find each
    /// other through their router, over the connections they already have.
    pub gossip: bool,
    pub file: Option<&'a Path>,
}

fn insert(c: &mut zenoh::Config, key: &str, v: &Value) -> Result<(), LinkError> {
    c.insert_json5(key, &v.to_string())
        .map_err(|e| LinkError::Config(format!("zenoh setting {key} = {v}: {e}")))
}

/// Builds the configuration. Endpoints are always explicit: an empty `listen` means no
/// listener (zenoh's peer default would listen on every interface).
pub fn build(s: &ZenohSettings<'_>) -> Result<zenoh::Config, LinkError> {
    let mut c = zenoh::Config::default();
    insert(&mut c, "mode", &json!(s.mode))?;
    insert(&mut c, "listen/endpoints", &json!(s.listen))?;
    insert(&mut c, "connect/endpoints", &json!(s.connect))?;
    insert(
        &mut c,
        "scouting/multicast/enabled",
        &json!(s.multicast_scouting),
    )?;
    insert(
        &mut c,
        "scouting/gossip/enabled",
        &json!(s.multicast_scouting || s.gossip),
    )?;
    // Reconnect quickly when the other side comes back (the default backs off to 4 s).
    insert(
        &mut c,
        "connect/retry",
        &json!({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2.0}),
    )?;
    if let Some(f) = s.file {
        merge_file(&mut c, f)?;
    }
    Ok(c)
}

/// A peer that listens nowhere and only connects to `connect`, scouting off: the UAV's side of
/// a loopback test or bench.
pub fn connect_only(connect: &[String]) -> Result<zenoh::Config, LinkError> {
    build(&ZenohSettings {
        mode: "peer",
        listen: &[],
        connect,
        multicast_scouting: false,
        gossip: false,
        file: None,
    })
}

/// Merges a json5 file over `c`: every leaf of the file replaces the same key; arrays are
/// leaves (a file's `access_control/rules` replaces the list, it is not appended to).
pub fn merge_file(c: &mut zenoh::Config, path: &Path) -> Result<(), LinkError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| LinkError::Config(format!("{}: {e}", path.display())))?;
    // zenoh's own parser first: it names unknown keys and bad values.
    zenoh::Config::from_json5(&text)
        .map_err(|e| LinkError::Config(format!("{}: {e}", path.display())))?;
    let v: Value = json5::from_str(&text)
        .map_err(|e| LinkError::Config(format!("{}: {e}", path.display())))?;
    let Value::Object(map) = v else {
        return Err(LinkError::Config(format!(
            "{}: the top level must be an object",
            path.display()
        )));
    };
    for (k, v) in &map {
        merge_value(c, k, v).map_err(|e| LinkError::Config(format!("{}: {e}", path.display())))?;
    }
    Ok(())
}

fn merge_value(c: &mut zenoh::Config, key: &str, v: &Value) -> Result<(), LinkError> {
    if let Value::Object(map) = v
        && !map.is_empty()
    {
        let leafwise = map
            .iter()
            .try_for_each(|(k, child)| merge_value(c, &format!("{key}/{k}"), child));
        if leafwise.is_ok() {
            return Ok(());
        }
        // Some values (mode-dependent ones, optional sections) only take a whole object.
    }
    insert(c, key, v)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings<'a>(listen: &'a [String], file: Option<&'a Path>) -> ZenohSettings<'a> {
        ZenohSettings {
            mode: "peer",
            listen,
            connect: &[],
            multicast_scouting: false,
            gossip: false,
            file,
        }
    }

    #[test]
    fn explicit_endpoints_and_no_scouting() {
        let listen = vec!["tcp/127.0.0.1:7447".to_string()];
        let c = build(&settings(&listen, None)).unwrap();
        assert_eq!(
            c.get_json("listen/endpoints").unwrap(),
            r#"["tcp/127.0.0.1:7447"]"#
        );
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("scouting/gossip/enabled").unwrap(), "false");
        let c = build(&settings(&[], None)).unwrap();
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[]");
    }

    #[test]
    fn a_file_wins_key_by_key() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("z.json5");
        std::fs::write(
            &f,
            r#"{ // comments and trailing commas are json5
                listen: { endpoints: ["tls/127.0.0.1:7448"] },
                transport: { link: { protocols: ["tls"], tls: { enable_mtls: true, } } },
                access_control: { enabled: true, default_permission: "deny",
                  rules: [{ id: "r", permission: "allow", messages: ["put"], key_exprs: ["a/b"] }],
                  subjects: [{ id: "s", cert_common_names: ["uav1"] }],
                  policies: [{ rules: ["r"], subjects: ["s"] }] },
            }"#,
        )
        .unwrap();
        let listen = vec!["tcp/127.0.0.1:7447".to_string()];
        let c = build(&settings(&listen, Some(&f))).unwrap();
        assert_eq!(
            c.get_json("listen/endpoints").unwrap(),
            r#"["tls/127.0.0.1:7448"]"#
        );
        assert_eq!(
            c.get_json("transport/link/tls/enable_mtls").unwrap(),
            "true"
        );
        assert_eq!(c.get_json("access_control/enabled").unwrap(), "true");
        // Settings the file leaves alone stay.
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("mode").unwrap(), r#""peer""#);
    }

    #[test]
    fn a_bad_file_is_an_error_that_names_it() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("bad.json5");
        std::fs::write(&f, "{ no_such_section: { x: 1 } }").unwrap();
        let e = build(&settings(&[], Some(&f))).unwrap_err().to_string();
        assert!(e.contains("bad.json5"), "{e}");
        let e = build(&settings(&[], Some(&dir.path().join("missing.json5"))))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.json5"), "{e}");
    }
}
