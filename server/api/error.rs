//! The one error shape of the API: `{"error": {"code", "message", "field"}}` with the right
//! status. Handlers return [`ApiResult`] and use `?`: store, I/O and task errors become 500s
//! through `From`; everything a client can get wrong is a 4xx variant of its own.

use axum::Json;
use axum::http::{HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// Seconds a client is asked to wait after a 429 or 503.
pub const RETRY_AFTER_SECS: u64 = 5;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("{0}")]
    BadRequest(String),
    /// A field out of range or of the wrong kind.
    #[error("{field}: {message}")]
    InvalidField { field: String, message: String },
    /// The body arrived whole but is not an image the service can use.
    #[error("{0}")]
    InvalidImage(String),
    #[error("{0}")]
    NotFound(String),
    #[error("this server needs 'Authorization: Bearer <token>'")]
    Unauthorized,
    #[error("{0}")]
    Forbidden(String),
    #[error("{0}")]
    MethodNotAllowed(String),
    #[error("{0}")]
    Conflict(String),
    /// It existed, and is gone for good (an evicted recording, an unfinished one).
    #[error("{0}")]
    Gone(String),
    #[error("{0}")]
    TooLarge(String),
    #[error("{0}")]
    UnsupportedMediaType(String),
    #[error("the {kind} queue is full ({capacity} waiting); retry later")]
    QueueFull { kind: &'static str, capacity: usize },
    /// A shared budget (upload pixels) is spent for now.
    #[error("{0}")]
    Busy(String),
    #[error("the server is shutting down")]
    Stopping,
    /// The database does not answer: retry later.
    #[error("the database is unreachable: {0}")]
    StoreUnavailable(String),
    #[error("{0}")]
    InsufficientStorage(String),
    #[error("database: {0}")]
    Database(crate::store::StoreError),
    #[error("I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("a background task failed: {0}")]
    Task(#[from] tokio::task::JoinError),
    #[error("{0:#}")]
    Internal(anyhow::Error),
}

impl From<crate::store::StoreError> for ApiError {
    /// A database that does not answer is a 503 (retry), not the server's fault.
    fn from(e: crate::store::StoreError) -> Self {
        if e.is_unavailable() {
            ApiError::StoreUnavailable(e.to_string())
        } else {
            ApiError::Database(e)
        }
    }
}

impl From<anyhow::Error> for ApiError {
    fn from(e: anyhow::Error) -> Self {
        match e.downcast::<crate::store::StoreError>() {
            Ok(store) => store.into(),
            Err(e) => ApiError::Internal(e),
        }
    }
}

#[derive(Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Serialize, utoipa::ToSchema)]
pub struct ErrorDetail {
    /// Machine-readable: bad_request, invalid_field, invalid_image, not_found, unauthorized, forbidden,
    /// method_not_allowed, conflict, gone, too_large, unsupported_media_type, queue_full,
    /// busy, stopping, store_unavailable, insufficient_storage, internal.
    pub code: String,
    /// For people; a field error's starts with the field's name.
    pub message: String,
    /// The request field that is wrong (`robots`, `removals[2].step`), for field errors.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

impl ApiError {
    /// A field out of range or of the wrong kind.
    pub fn field(field: impl Into<String>, message: impl std::fmt::Display) -> Self {
        Self::InvalidField {
            field: field.into(),
            message: message.to_string(),
        }
    }

    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::InvalidField { .. } | ApiError::InvalidImage(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::MethodNotAllowed(_) => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::Gone(_) => StatusCode::GONE,
            ApiError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::QueueFull { .. } | ApiError::Busy(_) => StatusCode::TOO_MANY_REQUESTS,
            ApiError::Stopping | ApiError::StoreUnavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::InsufficientStorage(_) => StatusCode::INSUFFICIENT_STORAGE,
            ApiError::Database(_) | ApiError::Io(_) | ApiError::Task(_) | ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn code(&self) -> &'static str {
        match self {
            ApiError::BadRequest(_) => "bad_request",
            ApiError::InvalidField { .. } => "invalid_field",
            ApiError::InvalidImage(_) => "invalid_image",
            ApiError::NotFound(_) => "not_found",
            ApiError::Unauthorized => "unauthorized",
            ApiError::Forbidden(_) => "forbidden",
            ApiError::MethodNotAllowed(_) => "method_not_allowed",
            ApiError::Conflict(_) => "conflict",
            ApiError::Gone(_) => "gone",
            ApiError::TooLarge(_) => "too_large",
            ApiError::UnsupportedMediaType(_) => "unsupported_media_type",
            ApiError::QueueFull { .. } => "queue_full",
            ApiError::Busy(_) => "busy",
            ApiError::Stopping => "stopping",
            ApiError::StoreUnavailable(_) => "store_unavailable",
            ApiError::InsufficientStorage(_) => "insufficient_storage",
            ApiError::Database(_) | ApiError::Io(_) | ApiError::Task(_) | ApiError::Internal(_) => "internal",
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        if status.is_server_error() {
            tracing::error!(error = %self, "request failed");
        }
        let field = match &self {
            ApiError::InvalidField { field, .. } => Some(field.clone()),
            _ => None,
        };
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code().to_string(),
                message: shorten_quoted(&self.to_string()),
                field: field.map(|f| shorten_quoted(&f)),
            },
        };
        let mut resp = (status, Json(body)).into_response();
        if matches!(status, StatusCode::TOO_MANY_REQUESTS | StatusCode::SERVICE_UNAVAILABLE) {
            resp.headers_mut().insert("retry-after", HeaderValue::from(RETRY_AFTER_SECS));
        }
        if status == StatusCode::UNAUTHORIZED {
            resp.headers_mut().insert("www-authenticate", HeaderValue::from_static("Bearer"));
        }
        resp
    }
}

pub type ApiResult<T> = Result<T, ApiError>;

/// Characters of a client's value an error quotes; the rest is cut to `…`.
pub const QUOTED_PREFIX: usize = 48;
/// Characters of a whole message.
const MESSAGE_CHARS: usize = 600;

/// A message that quotes at most a short prefix of each value it echoes: a run between
/// backticks, single or double quotes longer than [`QUOTED_PREFIX`] is cut, and the whole
/// message is bounded (serde and the validators quote the offending value whole).
pub fn shorten_quoted(message: &str) -> String {
    let mut out = String::with_capacity(message.len().min(MESSAGE_CHARS + 8));
    let mut open: Option<char> = None;
    let mut run = 0usize;
    let mut previous = ' ';
    for c in message.chars() {
        if out.chars().count() >= MESSAGE_CHARS {
            out.push('…');
            break;
        }
        match open {
            Some(q) if c == q => {
                open = None;
                out.push(c);
            }
            Some(_) => {
                run += 1;
                if run <= QUOTED_PREFIX {
                    out.push(c);
                } else if run == QUOTED_PREFIX + 1 {
                    out.push('…');
                }
            }
            None => {
                // An apostrophe inside a word ("server's") opens nothing.
                if matches!(c, '`' | '"') || (c == '\'' && !previous.is_alphanumeric()) {
                    open = Some(c);
                    run = 0;
                }
                out.push(c);
            }
        }
        previous = c;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_quoted_value_is_cut_to_a_prefix() {
        let long = "x".repeat(10_000);
        let m = shorten_quoted(&format!("dataset: unknown variant `{long}`, expected one of `mnist`, `campus`"));
        assert!(m.len() < 200, "{m}");
        assert!(m.contains("`mnist`"), "{m}");
        assert!(m.contains(&format!("`{}…`", "x".repeat(QUOTED_PREFIX))), "{m}");
    }
}
