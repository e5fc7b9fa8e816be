//! Extractors that answer in the API's error shape: a JSON body (`ApiJson`: the content
//! type checked, the whole body one JSON value, the wrong field named), a query string
//! (`ApiQuery`), path parameters (`ApiPath`) and an image upload (`ImageBody`).

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode, header};
use serde::de::DeserializeOwned;

use super::error::ApiError;

/// Largest accepted request body (map uploads included).
pub const MAX_BODY_BYTES: usize = 8 << 20;

pub fn content_type(headers: &HeaderMap) -> Option<String> {
    let value = headers.get(header::CONTENT_TYPE)?.to_str().ok()?;
    Some(value.split(';').next().unwrap_or("").trim().to_ascii_lowercase())
}

pub fn body_rejection(rej: BytesRejection) -> ApiError {
    if rej.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::TooLarge(format!("the body is over the {} MiB limit", MAX_BODY_BYTES >> 20))
    } else {
        ApiError::BadRequest(format!("cannot read the body: {}", rej.body_text()))
    }
}

/// Parses one JSON object that must fill the whole body, naming the field that is wrong.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    match bytes.iter().find(|b| !b.is_ascii_whitespace()) {
        None => return Err(ApiError::BadRequest("the request needs a JSON body".into())),
        Some(b'{') => {}
        Some(_) => return Err(ApiError::BadRequest("the body must be a JSON object".into())),
    }
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let value = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        if inner.is_syntax() || inner.is_eof() || path == "." {
            ApiError::BadRequest(format!("invalid JSON: {inner}"))
        } else {
            ApiError::field(path, inner)
        }
    })?;
    de.end()
        .map_err(|e| ApiError::BadRequest(format!("invalid JSON: {e} (one value per body)")))?;
    Ok(value)
}

/// A JSON request body: `Content-Type: application/json` (else 415), one value and nothing
/// after it (else 400), fields of the right kind (else 422 naming the field).
pub struct ApiJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        match content_type(req.headers()).as_deref() {
            Some("application/json") => {}
            other => {
                return Err(ApiError::UnsupportedMediaType(format!(
                    "send the body as 'Content-Type: application/json' (got {})",
                    other.map(|o| format!("'{o}'")).unwrap_or_else(|| "none".into())
                )));
            }
        }
        let bytes = Bytes::from_request(req, state).await.map_err(body_rejection)?;
        parse_json(&bytes).map(ApiJson)
    }
}

/// The query string as `T`; a value of the wrong kind is a 400 that says which.
pub struct ApiQuery<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequestParts<S> for ApiQuery<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, ApiError> {
        let query = parts.uri.query().unwrap_or("");
        serde_urlencoded::from_str(query)
            .map(ApiQuery)
            .map_err(|e| ApiError::BadRequest(format!("invalid query string: {e}")))
    }
}

/// Path parameters as `T`; one that cannot be read names no resource: 404.
pub struct ApiPath<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Send> FromRequestParts<S> for ApiPath<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        axum::extract::Path::<T>::from_request_parts(parts, state)
            .await
            .map(|p| ApiPath(p.0))
            .map_err(|e| ApiError::NotFound(format!("no such resource: {}", e.body_text())))
    }
}

/// An uploaded image: `Content-Type: image/png` or `image/jpeg` (else 415), not empty.
pub struct ImageBody(pub Bytes);

impl<S: Send + Sync> FromRequest<S> for ImageBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        match content_type(req.headers()).as_deref() {
            Some("image/png" | "image/jpeg") => {}
            _ => {
                return Err(ApiError::UnsupportedMediaType(
                    "send the map as 'Content-Type: image/png' or 'image/jpeg'".into(),
                ));
            }
        }
        let bytes = Bytes::from_request(req, state).await.map_err(body_rejection)?;
        if bytes.is_empty() {
            return Err(ApiError::BadRequest("the body must be a PNG or JPEG image".into()));
        }
        Ok(ImageBody(bytes))
    }
}
