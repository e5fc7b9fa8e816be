//! A job's Server-Sent Events, read from its step rows in the store: a mission's `step`
//! events, a training's `progress` events, then one `end` event. Live and replayed streams
//! read the same rows, on any node, so a replay is the live stream byte for byte.

use std::convert::Infallible;

use axum::response::sse::Event;
use futures::Stream;

use super::common::job_row;
use super::error::{ApiError, ApiResult};
use super::state::AppState;
use crate::jobs::{JobKind, JobStatus, end_event};

/// A job's events as an SSE body streams them.
pub fn job_events(
    s: &AppState,
    id: &str,
    kind: JobKind,
    line_event: &'static str,
) -> ApiResult<futures::stream::BoxStream<'static, Result<Event, Infallible>>> {
    use futures::StreamExt;
    let row = job_row(s, id, kind)?;
    if row.status.is_finished() && row.steps > 0 && s.store.steps_from(&row.id, 0, 1)?.is_empty() {
        return Err(ApiError::Gone(format!(
            "this {}'s step log was evicted by the disk quota",
            kind.as_str()
        )));
    }
    Ok(JobFeed {
        state: s.clone(),
        id: row.id,
        line_event,
        sent: 0,
        buffered: std::collections::VecDeque::new(),
        finished: false,
    }
    .into_stream()
    .boxed())
}

/// How often a stream looks for new steps.
const DB_POLL: std::time::Duration = std::time::Duration::from_millis(100);

/// A job's events: its step rows in order, polled while it runs, then the end event from
/// its row — the same text as a replay, on any node.
struct JobFeed {
    state: AppState,
    id: String,
    line_event: &'static str,
    sent: usize,
    buffered: std::collections::VecDeque<String>,
    finished: bool,
}

impl JobFeed {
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
                let lines = s.store.steps_from(&id, from, 256)?;
                if !lines.is_empty() {
                    return Ok((lines, None));
                }
                // Caught up: the row, then the steps once more — those written before it
                // finished are all there when read after it.
                let row = s.store.job(&id)?;
                Ok((s.store.steps_from(&id, from, 256)?, Some(row)))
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
