//! What the HTTP side holds beside the job engine (`jobs::Engine`): who may call the server
//! and from where, the budget of pixels uploads may decode at once, and the live Rerun
//! proxy whose readers are on the API's port. `AppState` reads through to the engine, so a
//! handler writes `s.store` or `s.model(…)`.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use super::error::{ApiError, ApiResult};
use super::live::{LiveOptions, LiveProxy};
use crate::jobs::{Engine, EngineInner, EngineOptions, Limits};

/// Who may call the server, and from where.
#[derive(Clone, Debug, Default)]
pub struct Security {
    /// With a token, every `/api` route but health and the OpenAPI document needs
    /// `Authorization: Bearer <token>`.
    pub token: Option<String>,
    /// Host names (with or without port) accepted besides loopback ones (DNS rebinding).
    pub allowed_hosts: Vec<String>,
    /// Origins that may call the API from a browser page of their own (CORS).
    pub cors_origins: Vec<String>,
}

/// How to build a server's state: the engine's options (read and written through this),
/// and the HTTP side's.
#[derive(Clone, Debug)]
pub struct StateOptions {
    pub engine: EngineOptions,
    pub security: Security,
    /// The Rerun gRPC proxy running missions stream into (off: `None`).
    pub live: Option<LiveOptions>,
}

impl StateOptions {
    /// Defaults for everything but where the data and the models are.
    pub fn new(data: PathBuf, models: PathBuf) -> Self {
        Self {
            engine: EngineOptions::new(data, models),
            security: Security::default(),
            live: None,
        }
    }
}

impl std::ops::Deref for StateOptions {
    type Target = EngineOptions;
    fn deref(&self) -> &EngineOptions {
        &self.engine
    }
}

impl std::ops::DerefMut for StateOptions {
    fn deref_mut(&mut self) -> &mut EngineOptions {
        &mut self.engine
    }
}

pub struct Inner {
    pub engine: Engine,
    pub security: Security,
    /// Decoded pixels of the uploads in progress.
    pub upload_pixels: Arc<tokio::sync::Semaphore>,
    /// The live Rerun proxy, while it runs.
    pub live_proxy: Mutex<Option<LiveProxy>>,
    /// Whether viewers can read the live proxy (on the API's port).
    pub live_streaming: bool,
}

impl std::ops::Deref for Inner {
    type Target = EngineInner;
    fn deref(&self) -> &EngineInner {
        &self.engine
    }
}

/// The state handlers share; cheap to clone.
#[derive(Clone)]
pub struct AppState(pub Arc<Inner>);

impl std::ops::Deref for AppState {
    type Target = Inner;
    fn deref(&self) -> &Inner {
        &self.0
    }
}

impl AppState {
    /// The live proxy started (when asked for), then the engine streaming into it (its
    /// threads not yet started: `jobs::start`).
    pub fn new(opts: &StateOptions) -> anyhow::Result<Self> {
        let live_proxy = opts.live.as_ref().and_then(|o| match LiveProxy::start(o) {
            Ok(p) => {
                tracing::info!("missions stream live to {}", p.sdk_url);
                Some(p)
            }
            Err(e) => {
                tracing::warn!("no live Rerun proxy on loopback port {}: {e}", o.write_port);
                None
            }
        });
        let engine = Engine::new(&opts.engine, live_proxy.as_ref().map(|p| p.sdk_url.clone()))?;
        let inner = Inner {
            engine,
            security: opts.security.clone(),
            upload_pixels: Arc::new(tokio::sync::Semaphore::new(opts.limits.upload_pixel_budget.max(1) as usize)),
            live_streaming: live_proxy.is_some(),
            live_proxy: Mutex::new(live_proxy),
        };
        Ok(Self(Arc::new(inner)))
    }

    /// Stops the engine (`EngineInner::shutdown`), then the live proxy.
    pub fn shutdown(&self) {
        self.engine.shutdown();
        if let Some(mut proxy) = self.live_proxy.lock().unwrap_or_else(|p| p.into_inner()).take() {
            proxy.stop();
        }
    }

    /// Runs `f` on the blocking pool (SQLite, files, large serialisation), so the async
    /// threads stay free for other requests.
    pub async fn blocking<R: Send + 'static>(&self, f: impl FnOnce(&AppState) -> ApiResult<R> + Send + 'static) -> ApiResult<R> {
        let s = self.clone();
        tokio::task::spawn_blocking(move || {
            let result = f(&s);
            if let Err(ApiError::Database(_) | ApiError::StoreUnavailable(_)) = &result {
                s.metrics.store_error();
            }
            result
        })
        .await?
    }
}

/// A 422 on `field` when `work` robot-steps is over the cap.
pub fn check_job_size(limits: &Limits, field: &str, work: u64) -> ApiResult<()> {
    if work > limits.max_job_robot_steps {
        return Err(ApiError::field(
            field,
            format!(
                "{work} robot-steps is more than one job may run on this server (--max-job-robot-steps {})",
                limits.max_job_robot_steps
            ),
        ));
    }
    Ok(())
}

/// A server's state with its threads claiming jobs.
pub fn start(opts: &StateOptions) -> anyhow::Result<AppState> {
    let state = AppState::new(opts)?;
    crate::jobs::start(&state.engine)?;
    Ok(state)
}
