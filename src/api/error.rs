//! Every failure a client can meet, and its gRPC status, in one place. Messages are written for a WMS
//! operator: which field, what was wrong, what is allowed.

use tonic::{Code, Status};

use crate::batcher::{ItemError, SubmitError};
use crate::store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("{0}")]
    InvalidArgument(String),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    ResourceExhausted(String),
    /// The inference queue is full; `retry_after` is the server's estimate of when places free up,
    /// sent as gRPC's `grpc-retry-pushback-ms` so clients back off instead of spinning.
    #[error("{message}")]
    Overloaded {
        message: String,
        retry_after: std::time::Duration,
    },
    #[error("{0}")]
    DeadlineExceeded(String),
    #[error("{0}")]
    Unavailable(String),
    #[error("{0}")]
    Aborted(String),
    #[error("{0}")]
    Internal(String),
}

impl ApiError {
    pub fn invalid(msg: impl Into<String>) -> Self {
        Self::InvalidArgument(msg.into())
    }

    pub fn internal(err: impl std::fmt::Display) -> Self {
        Self::Internal(err.to_string())
    }

    pub fn code(&self) -> Code {
        match self {
            Self::InvalidArgument(_) => Code::InvalidArgument,
            Self::NotFound(_) => Code::NotFound,
            Self::ResourceExhausted(_) | Self::Overloaded { .. } => Code::ResourceExhausted,
            Self::DeadlineExceeded(_) => Code::DeadlineExceeded,
            Self::Unavailable(_) => Code::Unavailable,
            Self::Aborted(_) => Code::Aborted,
            Self::Internal(_) => Code::Internal,
        }
    }
}

impl From<ApiError> for Status {
    fn from(e: ApiError) -> Self {
        if let ApiError::Internal(msg) = &e {
            // Details stay in the log; the client gets a stable message.
            tracing::error!(error = %msg, "internal error");
            return Status::internal("internal error; see the server log");
        }
        let mut status = Status::new(e.code(), e.to_string());
        if let ApiError::Overloaded { retry_after, .. } = &e {
            let ms = retry_after.as_millis().max(1).to_string();
            if let Ok(v) = ms.parse() {
                status.metadata_mut().insert(RETRY_PUSHBACK, v);
            }
        }
        status
    }
}

/// The trailer of gRPC's retry design (A6) that tells a client how long to wait before retrying.
pub const RETRY_PUSHBACK: &str = "grpc-retry-pushback-ms";

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound(_) => Self::NotFound(e.to_string()),
            StoreError::TooManyPatches { .. } => Self::InvalidArgument(e.to_string()),
            StoreError::Conflict(_) => Self::Aborted(format!("{e}; retry the call")),
            other if other.is_unavailable() => {
                // The cause (refused, timed out) is for the log; the client only needs to retry.
                tracing::warn!(error = %other, "registry database unavailable");
                Self::Unavailable("the SKU registry database is unreachable; retry shortly".into())
            }
            other => Self::Internal(other.to_string()),
        }
    }
}

impl From<SubmitError> for ApiError {
    fn from(e: SubmitError) -> Self {
        match e {
            SubmitError::QueueFull { .. } => Self::ResourceExhausted(e.to_string()),
            SubmitError::ShuttingDown => Self::Unavailable(e.to_string()),
            SubmitError::Empty => Self::Internal(e.to_string()),
        }
    }
}

impl From<ItemError> for ApiError {
    fn from(e: ItemError) -> Self {
        match e {
            ItemError::DeadlineExceeded { .. } => Self::DeadlineExceeded(e.to_string()),
            ItemError::ShuttingDown => Self::Unavailable(e.to_string()),
            ItemError::Failed(m) => Self::Internal(m),
        }
    }
}
