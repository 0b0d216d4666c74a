//! Helpers shared by the server's test binaries (each compiles this module on its own and
//! uses part of it).
#![allow(dead_code)]

use futures_util::StreamExt;
use runcast_server::Server;
use runcast_server::protocol::{FrameHeader, HEADER_LEN};
use serde_json::Value;
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

pub type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Connects with `token`, and the `origin` and `host` headers if given; an HTTP refusal is
/// its status code.
pub async fn connect_with(
    s: &Server,
    token: &str,
    origin: Option<&str>,
    host: Option<&str>,
) -> Result<Ws, u16> {
    let url = format!("ws://127.0.0.1:{}/ws?token={token}", s.addr.port());
    let mut req = url.into_client_request().unwrap();
    if let Some(o) = origin {
        req.headers_mut().insert("origin", o.parse().unwrap());
    }
    if let Some(h) = host {
        req.headers_mut().insert("host", h.parse().unwrap());
    }
    match tokio_tungstenite::connect_async(req).await {
        Ok((ws, _)) => Ok(ws),
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => Err(r.status().as_u16()),
        Err(e) => panic!("unexpected connection error: {e}"),
    }
}

/// Connects as the server's own page does: its token, its origin.
pub async fn connect(s: &Server) -> Ws {
    let origin = format!("http://127.0.0.1:{}", s.addr.port());
    connect_with(s, &s.token, Some(&origin), None)
        .await
        .unwrap()
}

/// A message from the server: JSON, or a frame's header and payload.
pub enum In {
    Json(Value),
    Frame(FrameHeader, Vec<u8>),
}

/// The next JSON or binary message from `rx` (a socket or its receiving half).
pub async fn next<S>(rx: &mut S) -> In
where
    S: StreamExt<Item = Result<Message, tokio_tungstenite::tungstenite::Error>> + Unpin,
{
    // One deadline for the message, however many pings come before it (a wait per message
    // read never ends while the server pings).
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    loop {
        let m = tokio::time::timeout_at(deadline, rx.next())
            .await
            .expect("timed out waiting for the server")
            .expect("socket closed")
            .expect("socket error");
        match m {
            Message::Text(t) => return In::Json(serde_json::from_str(t.as_str()).unwrap()),
            Message::Binary(b) => {
                let h = FrameHeader::decode(&b).expect("frame header");
                return In::Frame(h, b[HEADER_LEN..].to_vec());
            }
            _ => continue,
        }
    }
}
