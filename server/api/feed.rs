//! A job's Server-Sent Events, read from its step file: a mission's `step` events, a
//! training's `progress` events, then one `end` event. Live and replayed streams read the
//! same file, so a replay is the live stream byte for byte.

use std::convert::Infallible;
use std::path::PathBuf;
use std::sync::Arc;

use axum::response::sse::Event;
use futures::Stream;
use tokio::io::AsyncBufReadExt;

use super::common::job_row;
use super::error::{ApiError, ApiResult};
use super::state::AppState;
use crate::jobs::{JobKind, JobStatus, LiveJob, end_event};

type StepLines = tokio::io::Lines<tokio::io::BufReader<tokio::fs::File>>;

/// A job's event stream: its step file's lines as events named `line_event` — waiting for
/// each new one while the job runs — then the `end` event.
pub struct JobFeed {
    line_event: &'static str,
    path: PathBuf,
    lines: Option<StepLines>,
    sent: usize,
    /// Set while the mission runs.
    live: Option<(Arc<LiveJob>, tokio::sync::watch::Receiver<usize>)>,
    /// The end event of a finished mission.
    stored_end: String,
    finished: bool,
}

impl JobFeed {
    pub fn open(s: &AppState, id: &str, kind: JobKind, line_event: &'static str) -> ApiResult<Self> {
        let mut row = job_row(s, id, kind)?;
        let live = s.live_job(&row.id);
        if live.is_none() && !row.status.is_finished() {
            // It ended between the two reads: its row has its end now.
            row = job_row(s, id, kind)?;
        }
        let path = s.store.steps_path(&row.id);
        if live.is_none() && row.steps > 0 && !path.exists() {
            return Err(ApiError::Gone(format!(
                "this {}'s step log was evicted by the disk quota",
                kind.as_str()
            )));
        }
        Ok(Self {
            line_event,
            path,
            lines: None,
            sent: 0,
            live: live.map(|l| {
                let rx = l.tx.subscribe();
                (l, rx)
            }),
            stored_end: end_event(row.status, row.error.as_deref(), row.result.as_ref()),
            finished: false,
        })
    }

    async fn next_line(&mut self) -> Option<String> {
        if self.lines.is_none() {
            let file = tokio::fs::File::open(&self.path).await.ok()?;
            self.lines = Some(tokio::io::BufReader::new(file).lines());
        }
        self.lines.as_mut()?.next_line().await.ok().flatten()
    }

    /// The events, one at a time, as an SSE body streams them.
    pub fn into_stream(self) -> impl Stream<Item = Result<Event, Infallible>> {
        futures::stream::unfold(self, |mut feed| async move {
            let event = feed.next_event().await?;
            Some((Ok(event), feed))
        })
    }

    fn line(&self, data: &str) -> Event {
        Event::default().event(self.line_event).data(data)
    }

    fn end(&mut self, data: String) -> Option<Event> {
        self.finished = true;
        Some(Event::default().event("end").data(data))
    }

    async fn next_event(&mut self) -> Option<Event> {
        if self.finished {
            return None;
        }
        if self.live.is_none() {
            return match self.next_line().await {
                Some(line) => Some(self.line(&line)),
                None => {
                    let end = std::mem::take(&mut self.stored_end);
                    self.end(end)
                }
            };
        }
        loop {
            let (live, written, done) = {
                let (live, rx) = self.live.as_mut()?;
                rx.borrow_and_update();
                (live.clone(), live.steps(), live.is_done())
            };
            if self.sent < written {
                if let Some(line) = self.next_line().await {
                    self.sent += 1;
                    return Some(self.line(&line));
                }
                // Counted but not readable yet: look again shortly.
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                continue;
            }
            if done {
                return self.end(live.end().unwrap_or_default());
            }
            let (_, rx) = self.live.as_mut()?;
            if rx.changed().await.is_err() {
                return self.end(end_event(JobStatus::Failed, Some("stopped"), None));
            }
        }
    }
}

/// A job's events as an SSE body streams them: from the shared store's step rows for a
/// job any node of a deployment may be running, else from this node's step file.
pub fn job_events(
    s: &AppState,
    id: &str,
    kind: JobKind,
    line_event: &'static str,
) -> ApiResult<futures::stream::BoxStream<'static, Result<Event, Infallible>>> {
    use futures::StreamExt;
    if let Some(pg) = s.store.shared() {
        let row = job_row(s, id, kind)?;
        if row.status.is_finished() && row.steps > 0 && pg.steps_from(&row.id, 0, 1)?.is_empty() {
            return Err(ApiError::Gone(format!(
                "this {}'s step log was evicted by the disk quota",
                kind.as_str()
            )));
        }
        return Ok(DbFeed {
            state: s.clone(),
            id: row.id,
            line_event,
            sent: 0,
            buffered: std::collections::VecDeque::new(),
            finished: false,
        }
        .into_stream()
        .boxed());
    }
    Ok(JobFeed::open(s, id, kind, line_event)?.into_stream().boxed())
}

/// How often a stream from the shared store looks for new steps.
const DB_POLL: std::time::Duration = std::time::Duration::from_millis(100);

/// A job's events from the shared store: its step rows in order, polled while it runs,
/// then the end event from its row — the same text as a replay, on any node.
struct DbFeed {
    state: AppState,
    id: String,
    line_event: &'static str,
    sent: usize,
    buffered: std::collections::VecDeque<String>,
    finished: bool,
}

impl DbFeed {
    fn into_stream(self) -> impl Stream<Item = Result<Event, Infallible>> {
        futures::stream::unfold(self, |mut feed| async move {
            let event = feed.next_event().await?;
            Some((Ok(event), feed))
        })
    }

    /// Reads the next rows; with none new, the job's end event once it has finished.
    async fn poll(&mut self) -> Result<Option<String>, ApiError> {
        let (id, from) = (self.id.clone(), self.sent);
        let (lines, row) = self
            .state
            .blocking(move |s| {
                let pg = s.store.shared().expect("a shared store");
                let lines = pg.steps_from(&id, from, 256)?;
                if !lines.is_empty() {
                    return Ok((lines, None));
                }
                // Caught up: the row, then the steps once more — those written before it
                // finished are all there when read after it.
                let row = s.store.job(&id)?;
                Ok((pg.steps_from(&id, from, 256)?, Some(row)))
            })
            .await?;
        if !lines.is_empty() {
            self.sent += lines.len();
            self.buffered.extend(lines);
            return Ok(None);
        }
        Ok(match row.flatten() {
            Some(row) if row.status.is_finished() => Some(end_event(row.status, row.error.as_deref(), row.result.as_ref())),
            Some(_) => None,
            None => Some(end_event(JobStatus::Failed, Some("deleted"), None)),
        })
    }

    async fn next_event(&mut self) -> Option<Event> {
        if self.finished {
            return None;
        }
        loop {
            if let Some(line) = self.buffered.pop_front() {
                return Some(Event::default().event(self.line_event).data(line));
            }
            let stopping = self.state.is_stopping();
            match self.poll().await {
                Ok(Some(end)) => {
                    self.finished = true;
                    return Some(Event::default().event("end").data(end));
                }
                Ok(None) if !self.buffered.is_empty() => continue,
                Ok(None) if stopping => {
                    self.finished = true;
                    return Some(
                        Event::default()
                            .event("end")
                            .data(end_event(JobStatus::Failed, Some("stopped"), None)),
                    );
                }
                Ok(None) => tokio::time::sleep(DB_POLL).await,
                Err(e) => {
                    tracing::warn!(job = self.id, "event stream: {e}");
                    tokio::time::sleep(DB_POLL * 5).await;
                }
            }
        }
    }
}
