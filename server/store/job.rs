//! What the store keeps of a job besides its request: its kind and where it is in its life.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// The kinds of job, each with its own queue and workers so none waits for another.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobKind {
    Mission,
    Evaluation,
    Training,
}

impl JobKind {
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Mission => "mission",
            JobKind::Evaluation => "evaluation",
            JobKind::Training => "training",
        }
    }
    /// The API collection of this kind's jobs (`/api/<collection>/<id>`).
    pub fn collection(self) -> &'static str {
        match self {
            JobKind::Mission => "missions",
            JobKind::Evaluation => "evaluations",
            JobKind::Training => "trainings",
        }
    }
    /// The id prefix of this kind's jobs.
    pub fn id_prefix(self) -> &'static str {
        match self {
            JobKind::Mission => "m",
            JobKind::Evaluation => "e",
            JobKind::Training => "t",
        }
    }
}

impl FromStr for JobKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "mission" => Ok(JobKind::Mission),
            "evaluation" => Ok(JobKind::Evaluation),
            "training" => Ok(JobKind::Training),
            other => Err(format!("unknown job kind '{other}'")),
        }
    }
}

/// Where a job is in its life: queued → running → done, failed or cancelled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Done,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Done => "done",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }
    pub fn is_finished(self) -> bool {
        !matches!(self, JobStatus::Queued | JobStatus::Running)
    }
}

impl FromStr for JobStatus {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "queued" => JobStatus::Queued,
            "running" => JobStatus::Running,
            "done" => JobStatus::Done,
            "failed" => JobStatus::Failed,
            "cancelled" => JobStatus::Cancelled,
            other => return Err(format!("unknown job status '{other}'")),
        })
    }
}

/// The error of a job that the server stopped (or lost, after a crash) before it finished.
pub const INTERRUPTED: &str = "interrupted";
