use std::path::PathBuf;

/// Everything that can go wrong in the core library.
///
/// Readers report what they found and what they expected, so a user with a broken file gets a
/// message that points at the fix rather than a panic.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Format(String),
    #[error("unsupported: {0}")]
    Unsupported(String),
    #[error(
        "volume too large: {voxels} voxels exceeds the limit of {limit} (raise it with --max-voxels)"
    )]
    TooLarge { voxels: u128, limit: u64 },
    #[error("invalid transfer function: {0}")]
    TransferFunction(String),
    #[error("invalid camera: {0}")]
    Camera(String),
    #[error("corrupt run stream: {0}")]
    Codec(String),
    #[error("invalid argument: {0}")]
    Invalid(String),
    /// A cache would pass the run image's memory limit; the caller may do without it.
    #[error("{0}")]
    MemoryLimit(String),
    /// The caller asked for the work to stop (its page went away, say).
    #[error("cancelled")]
    Cancelled,
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn format(msg: impl Into<String>) -> Self {
        Error::Format(msg.into())
    }
}
