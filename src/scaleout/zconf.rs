//! The zenoh session of the scale-out nodes: diver's defaults (peer mode, no multicast or gossip
//! scouting, short open timeout: a host talks only to the endpoints it is given) plus an optional
//! JSON5 config file for what a deployment must own: user/password authentication
//! (`transport/auth/usrpwd`) and the access-control list (`access_control`). See
//! `examples/multihost/` for the shipped files and how to make the credentials.

use std::path::PathBuf;

use anyhow::{Context, Result, anyhow};

/// zenoh options shared by `diver actor` and `diver ingress`.
#[derive(clap::Args, Debug, Clone)]
pub struct ZenohArgs {
    /// Session name: the key space is `diver/<session>/...`, so two experiments can share hosts.
    #[arg(long, default_value = "default")]
    pub session: String,
    /// zenoh endpoint to listen on (repeatable), e.g. tcp/10.0.0.1:7450.
    #[arg(long)]
    pub listen: Vec<String>,
    /// zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.1:7450.
    #[arg(long)]
    pub connect: Vec<String>,
    /// JSON5 zenoh config file (authentication, ACL, compression); `--listen`/`--connect` and
    /// diver's scouting defaults are applied on top of it.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Compress zenoh batches (lz4). Both ends must enable it for it to be used.
    #[arg(long)]
    pub compression: bool,
}

impl ZenohArgs {
    /// The effective zenoh config.
    pub fn config(&self) -> Result<zenoh::Config> {
        let mut c = match &self.zenoh_config {
            Some(p) => zenoh::Config::from_file(p)
                .map_err(|e| anyhow!("zenoh config {}: {e}", p.display()))?,
            None => zenoh::Config::default(),
        };
        let list = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
        let mut set: Vec<(&str, String)> = vec![
            ("mode", "\"peer\"".into()),
            ("scouting/multicast/enabled", "false".into()),
            ("scouting/gossip/enabled", "false".into()),
            ("transport/unicast/open_timeout", "2000".into()),
            ("listen/endpoints", list(&self.listen)),
            ("connect/endpoints", list(&self.connect)),
        ];
        if self.compression {
            set.push(("transport/unicast/compression/enabled", "true".into()));
        }
        for (k, v) in set {
            c.insert_json5(k, &v)
                .map_err(|e| anyhow!("zenoh config {k}={v}: {e}"))?;
        }
        // Peers retry their connect endpoints in the background (zenoh default for peer mode),
        // so an actor may start before its learner and survives a learner restart.
        Ok(c)
    }

    pub fn open(&self) -> Result<zenoh::Session> {
        use zenoh::Wait;
        if self.session.is_empty() || self.session.contains(['*', '$', '#', '?', '/']) {
            return Err(anyhow!(
                "--session must be one key chunk, got {:?}",
                self.session
            ));
        }
        zenoh::open(self.config()?)
            .wait()
            .map_err(|e| {
                anyhow!(
                    "zenoh open (listen {:?}, connect {:?}): {e}",
                    self.listen,
                    self.connect
                )
            })
            .context("opening the zenoh session")
    }
}
