//! A router and nothing else, for learners that connect to it as clients: several runs (the
//! study's units on Slurm) behind one router with TLS, credentials and the ACL of
//! `deploy/zenohd/router.json5` (deploy/README.md, "More runs on one router").

use autombpo_proto::connect::ZenohArgs;
use tokio_util::sync::CancellationToken;
use tracing::info;

use crate::error::{Error, Result};

/// Routes until `shutdown`. `router serving` is logged once the listeners are bound, which is
/// what a supervisor waits for (a QUIC port cannot be probed by a TCP connect).
pub async fn serve(args: &ZenohArgs, shutdown: CancellationToken) -> Result<()> {
    let config = args.zenoh_config()?;
    let mode = config.get_json("mode").unwrap_or_default();
    if mode.trim_matches('"') != "router" {
        return Err(Error::Usage(format!(
            "router: the session's mode is {mode}, not \"router\": give --zenoh-mode router or a router config"
        )));
    }
    let listening = config.get_json("listen/endpoints").unwrap_or_default();
    let session = zenoh::open(config).await.map_err(Error::zenoh)?;
    info!(zid = %session.zid(), listen = %listening, "router serving");
    shutdown.cancelled().await;
    session.close().await.map_err(Error::zenoh)?;
    Ok(())
}
