//! The service's Rerun gRPC proxy: every running mission streams into it step by step as
//! its own recording (beside its `.rrd` file), and viewers read it through the API's own
//! port — `rerun --connect rerun+http://HOST:PORT/proxy` with the API's address, or the
//! web viewer at `/viewer/?url=rerun%2Bhttp://HOST:PORT/proxy` — behind the same door as
//! the API: the `Host` check, and with `--token` the token (the hosted viewer's session
//! cookie, which a token holder gets from `POST /api/viewer-session`).
//!
//! One [`MessageProxy`] serves two doors. Readers: `ReadMessages`/`ReadTables`, mounted on
//! the API router ([`LiveProxy::readers`]). Writers: `WriteMessages` only, on a port bound
//! to loopback that no reader can use, where the missions of this machine send their
//! steps. The proxy keeps a bounded history (dropping the oldest past it) and runs on its
//! own thread and runtime, stopping with the server.

use std::net::SocketAddr;
use std::sync::Arc;

use axum::Router;
use re_grpc_server::MessageProxy;
use re_protos::sdk_comms::v1alpha1::message_proxy_service_server::MessageProxyServiceServer;
use tower::Layer as _;

use super::error::ApiError;
use super::listener::{self, ConnectionLimits};

/// The gRPC methods a viewer calls to read the proxy.
const READ_METHODS: [&str; 2] = [
    "/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages",
    "/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadTables",
];
const WRITE_METHOD: &str = "/rerun.sdk_comms.v1alpha1.MessageProxyService/WriteMessages";

/// A read request is a few bytes; a write carries a step's chunks.
const MAX_READ_REQUEST_BYTES: usize = 64 << 10;
const MAX_WRITE_MESSAGE_BYTES: usize = 256 << 20;
/// How long a stopping proxy waits for missions still writing (they flushed already).
const WRITERS_DRAIN: std::time::Duration = std::time::Duration::from_secs(2);

/// Whether `path` is one of the proxy's read methods (guarded like `/api`).
pub fn is_read_path(path: &str) -> bool {
    READ_METHODS.contains(&path)
}

/// How the proxy is started.
#[derive(Clone, Debug)]
pub struct LiveOptions {
    /// The loopback port missions write into (0: any free one).
    pub write_port: u16,
    /// Bytes of history the proxy keeps for viewers that connect late.
    pub memory_limit: u64,
}

/// A running proxy.
pub struct LiveProxy {
    /// Where missions send their steps (this machine's loopback).
    pub sdk_url: String,
    proxy: Arc<MessageProxy>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl LiveProxy {
    /// Binds the writers' port (one in use is an error, so the server can go on without
    /// the proxy) and starts the proxy.
    pub fn start(o: &LiveOptions) -> anyhow::Result<Self> {
        let listener = std::net::TcpListener::bind(SocketAddr::from(([127, 0, 0, 1], o.write_port)))?;
        listener.set_nonblocking(true)?;
        let port = listener.local_addr()?.port();
        let options = re_grpc_server::ServerOptions {
            playback_behavior: re_grpc_server::PlaybackBehavior::OldestFirst,
            memory_limit: re_grpc_server::MemoryLimit::from_bytes(o.memory_limit),
            cors_allowed_origins: Vec::new(),
        };
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let (made, proxy) = std::sync::mpsc::channel();
        let thread = std::thread::Builder::new().name("mapswarm-rerun-proxy".into()).spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
                Ok(rt) => rt,
                Err(e) => return tracing::error!("the Rerun proxy has no runtime: {e}"),
            };
            rt.block_on(async move {
                // The proxy's event loop is a task of this runtime.
                let proxy = Arc::new(MessageProxy::new(options));
                let _ = made.send(proxy.clone());
                let writers = Router::new()
                    .route_service(
                        WRITE_METHOD,
                        MessageProxyServiceServer::from_arc(proxy).max_decoding_message_size(MAX_WRITE_MESSAGE_BYTES),
                    )
                    .fallback(|| async { ApiError::NotFound("this port takes the missions' writes only".into()) });
                match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => {
                        let stopped = async {
                            let _ = stopped.await;
                        };
                        listener::serve(l, writers, ConnectionLimits::default(), stopped, WRITERS_DRAIN).await
                    }
                    Err(e) => tracing::error!("the Rerun proxy cannot listen: {e}"),
                }
            });
        })?;
        let proxy = proxy.recv().map_err(|_| anyhow::anyhow!("the Rerun proxy did not start"))?;
        Ok(Self {
            sdk_url: format!("rerun+http://127.0.0.1:{port}/proxy"),
            proxy,
            stop: Some(stop),
            thread: Some(thread),
        })
    }

    /// The read methods as routes of the API's router (gRPC and gRPC-web).
    pub fn readers<S: Clone + Send + Sync + 'static>(&self) -> Router<S> {
        let service = tonic_web::GrpcWebLayer::new()
            .layer(MessageProxyServiceServer::from_arc(self.proxy.clone()).max_decoding_message_size(MAX_READ_REQUEST_BYTES));
        READ_METHODS
            .iter()
            .fold(Router::new(), |r, path| r.route_service(path, service.clone()))
    }

    /// Stops the proxy and waits for its thread.
    pub fn stop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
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
