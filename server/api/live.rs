//! The service's Rerun gRPC proxy: every running mission streams into it step by step as
//! its own recording (beside its `.rrd` file), so `rerun --connect rerun+http://HOST:PORT/proxy`
//! — or the web viewer at `/viewer/?url=rerun%2Bhttp://HOST:PORT/proxy` — shows missions
//! live. Its own port, bound on the HTTP server's address, with a memory limit past which
//! it drops the oldest data. It runs on its own thread and runtime, and stops with the
//! server.

use std::net::SocketAddr;

/// How the proxy is started.
#[derive(Clone, Debug)]
pub struct LiveOptions {
    pub bind: SocketAddr,
    /// Bytes of history the proxy keeps for viewers that connect late.
    pub memory_limit: u64,
    /// Browser origins (glob patterns) that may read it, besides loopback ones.
    pub cors_origins: Vec<String>,
}

/// A running proxy.
pub struct LiveProxy {
    /// Where missions send their steps (this machine).
    pub sdk_url: String,
    pub port: u16,
    stop: re_grpc_server::shutdown::Signal,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl LiveProxy {
    /// Binds the proxy (a port in use is an error, so the server can go on without it).
    pub fn start(o: &LiveOptions) -> anyhow::Result<Self> {
        // Bind once here so that a port in use is reported now, not on the proxy's thread.
        drop(std::net::TcpListener::bind(o.bind)?);
        let (stop, shutdown) = re_grpc_server::shutdown::shutdown();
        let options = re_grpc_server::ServerOptions {
            playback_behavior: re_grpc_server::PlaybackBehavior::OldestFirst,
            memory_limit: re_grpc_server::MemoryLimit::from_bytes(o.memory_limit),
            cors_allowed_origins: o.cors_origins.clone(),
        };
        let addr = o.bind;
        let thread = std::thread::Builder::new().name("mapswarm-rerun-proxy".into()).spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build();
            match rt {
                Ok(rt) => {
                    if let Err(e) = rt.block_on(re_grpc_server::serve(addr, options, shutdown)) {
                        tracing::error!("the Rerun proxy stopped: {e:#}");
                    }
                }
                Err(e) => tracing::error!("the Rerun proxy has no runtime: {e}"),
            }
        })?;
        let host = if addr.ip().is_unspecified() {
            "127.0.0.1".to_string()
        } else {
            addr.ip().to_string()
        };
        Ok(Self {
            sdk_url: format!("rerun+http://{host}:{}/proxy", addr.port()),
            port: addr.port(),
            stop,
            thread: Some(thread),
        })
    }

    /// Stops the proxy and waits for its thread.
    pub fn stop(&mut self) {
        self.stop.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for LiveProxy {
    fn drop(&mut self) {
        self.stop();
    }
}
