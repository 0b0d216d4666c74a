//! What can go wrong serving the editor.

/// An error of the server: starting it, or a page's build, frame or import.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The core library's: a build, a frame, a TF or a file it read.
    #[error(transparent)]
    Runcast(#[from] runcast::Error),
    /// Starting or running the server: the async runtime, the listening socket.
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    /// A configuration or a request that cannot be served.
    #[error("{0}")]
    Invalid(String),
    /// The renderer panicked while doing what is named.
    #[error("the renderer panicked while {0}")]
    Panicked(&'static str),
}

impl Error {
    pub(crate) fn io(what: impl Into<String>, source: std::io::Error) -> Self {
        Error::Io {
            what: what.into(),
            source,
        }
    }
}

pub type Result<T> = std::result::Result<T, Error>;
