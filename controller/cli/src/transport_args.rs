//! The transport options shared by `madrpc run`, `identify`, `ctl` and `bench loop`
//! (docs/protocol.md §12).

use shared_types::transport::TransportKind;
use std::path::PathBuf;

/// `--transport iceoryx2|zenoh` with the Zenoh endpoints.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TransportArgs {
    /// `iceoryx2` (this machine, shared memory) or `zenoh` (over the network; a build with the
    /// `zenoh` feature).
    #[arg(long, default_value = "iceoryx2")]
    pub transport: String,
    /// Zenoh: listen on this endpoint, `tcp/ADDR:PORT` or `udp/ADDR:PORT` (repeatable). With a
    /// spawned plant the default is a free loopback port.
    #[arg(long)]
    pub listen: Vec<String>,
    /// Zenoh: connect to this peer, `tcp/HOST:PORT` (repeatable).
    #[arg(long)]
    pub connect: Vec<String>,
    /// Zenoh: a configuration file (JSON5); --listen/--connect replace its endpoints, multicast
    /// scouting is always off.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
}

impl TransportArgs {
    /// The transport the options name (refused: an unknown name, endpoints with iceoryx2).
    pub fn kind(&self) -> Result<TransportKind, String> {
        TransportKind::from_flags(&self.transport, self.listen.clone(), self.connect.clone(), self.zenoh_config.clone())
    }
}
