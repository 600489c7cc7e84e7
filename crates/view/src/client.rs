//! A minimal Foxglove WebSocket client (the ws-protocol's v1 messages,
//! <https://github.com/foxglove/ws-protocol>), written from the protocol's specification, not
//! from the server: what the tests and `skyhook bench view` connect with in Foxglove's place.
//! It reads the server's advertisements, subscribes, and hands back each message's channel,
//! timestamp and payload.

use std::collections::BTreeMap;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde::Deserialize;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::Message;

/// The subprotocols offered: the Foxglove SDK's server (0.26) accepts `foxglove.sdk.v1`, older
/// servers (foxglove_bridge, the ws-protocol libraries) `foxglove.websocket.v1`; the messages
/// are the same.
pub const SUBPROTOCOLS: &str = "foxglove.sdk.v1, foxglove.websocket.v1";
/// The binary opcode of a message on a subscription.
const MESSAGE_DATA: u8 = 0x01;

/// A channel as the server advertises it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct AdvertisedChannel {
    pub id: u64,
    pub topic: String,
    pub encoding: String,
    pub schema_name: String,
    /// The schema: JSON text for `jsonschema`, base64 of a `FileDescriptorSet` for protobuf.
    pub schema: String,
    #[serde(default)]
    pub schema_encoding: Option<String>,
}

/// One message received on a subscription.
#[derive(Debug, Clone, PartialEq)]
pub struct ReceivedMessage {
    pub topic: String,
    /// The log time the server sent it with, ns since the UNIX epoch.
    pub log_time_ns: u64,
    pub payload: Vec<u8>,
}

/// What went wrong talking to a server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("connecting to {url}: {source}")]
    Connect {
        url: String,
        #[source]
        source: Box<tokio_tungstenite::tungstenite::Error>,
    },
    #[error("the connection failed: {0}")]
    Socket(#[from] Box<tokio_tungstenite::tungstenite::Error>),
    #[error("the server closed the connection")]
    Closed,
    #[error("the server sent a message that is not the protocol's: {0}")]
    Protocol(String),
    #[error("nothing came for {0:?}")]
    Timeout(Duration),
}

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A connected client.
pub struct FoxgloveClient {
    socket: Socket,
    /// Every channel advertised so far, by id.
    pub channels: BTreeMap<u64, AdvertisedChannel>,
    /// The server's name from its `serverInfo`.
    pub server_name: Option<String>,
    subscriptions: BTreeMap<u32, u64>,
}

impl FoxgloveClient {
    /// Connects to `url` (`ws://host:port`) with the Foxglove subprotocols.
    pub async fn connect(url: &str) -> Result<Self, ClientError> {
        let connect_error = |e| ClientError::Connect {
            url: url.to_owned(),
            source: Box::new(e),
        };
        let mut request = url.into_client_request().map_err(connect_error)?;
        request.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            HeaderValue::from_static(SUBPROTOCOLS),
        );
        let (socket, _) = tokio_tungstenite::connect_async(request)
            .await
            .map_err(connect_error)?;
        Ok(Self {
            socket,
            channels: BTreeMap::new(),
            server_name: None,
            subscriptions: BTreeMap::new(),
        })
    }

    /// Reads until at least `topics` are advertised (or `timeout`).
    pub async fn wait_for_channels(
        &mut self,
        topics: &[&str],
        timeout: Duration,
    ) -> Result<(), ClientError> {
        let deadline = tokio::time::Instant::now() + timeout;
        while !topics
            .iter()
            .all(|t| self.channels.values().any(|c| c.topic == *t))
        {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            if left.is_zero() {
                let missing: Vec<_> = topics
                    .iter()
                    .filter(|t| !self.channels.values().any(|c| c.topic == **t))
                    .collect();
                return Err(ClientError::Protocol(format!(
                    "not advertised within {timeout:?}: {missing:?}"
                )));
            }
            // Messages of earlier subscriptions are dropped here.
            self.next_message(left).await?;
        }
        Ok(())
    }

    /// Subscribes to every channel advertised so far that has no subscription yet.
    pub async fn subscribe_all(&mut self) -> Result<(), ClientError> {
        let mut subscriptions = Vec::new();
        for id in self.channels.keys() {
            if self.subscriptions.values().any(|c| c == id) {
                continue;
            }
            let sub = self.subscriptions.len() as u32 + 1;
            self.subscriptions.insert(sub, *id);
            subscriptions.push(serde_json::json!({ "id": sub, "channelId": id }));
        }
        if subscriptions.is_empty() {
            return Ok(());
        }
        let request = serde_json::json!({ "op": "subscribe", "subscriptions": subscriptions });
        self.send_text(request.to_string()).await
    }

    /// Subscribes to the channel of `topic`.
    pub async fn subscribe(&mut self, topic: &str) -> Result<(), ClientError> {
        let Some(id) = self
            .channels
            .values()
            .find(|c| c.topic == topic)
            .map(|c| c.id)
        else {
            return Err(ClientError::Protocol(format!("{topic} is not advertised")));
        };
        let sub = self.subscriptions.len() as u32 + 1;
        self.subscriptions.insert(sub, id);
        let request = serde_json::json!({
            "op": "subscribe",
            "subscriptions": [{ "id": sub, "channelId": id }],
        });
        self.send_text(request.to_string()).await
    }

    async fn send_text(&mut self, text: String) -> Result<(), ClientError> {
        self.socket
            .send(Message::Text(text.into()))
            .await
            .map_err(|e| ClientError::Socket(Box::new(e)))
    }

    /// The next message on a subscription; advertisements and other operations that come
    /// first are taken in on the way. `None` when only those came within `timeout`.
    pub async fn next_message(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<ReceivedMessage>, ClientError> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            let frame = match tokio::time::timeout(left, self.socket.next()).await {
                Err(_) => return Ok(None),
                Ok(None) => return Err(ClientError::Closed),
                Ok(Some(frame)) => frame.map_err(|e| ClientError::Socket(Box::new(e)))?,
            };
            match frame {
                Message::Text(text) => self.take_operation(&text)?,
                Message::Binary(bytes) => {
                    if bytes.first() != Some(&MESSAGE_DATA) {
                        continue;
                    }
                    if bytes.len() < 13 {
                        return Err(ClientError::Protocol(format!(
                            "a message frame of {} bytes (header is 13)",
                            bytes.len()
                        )));
                    }
                    let sub = u32::from_le_bytes(bytes[1..5].try_into().expect("4 bytes"));
                    let log_time_ns = u64::from_le_bytes(bytes[5..13].try_into().expect("8 bytes"));
                    let topic = self
                        .subscriptions
                        .get(&sub)
                        .and_then(|c| self.channels.get(c))
                        .map(|c| c.topic.clone())
                        .ok_or_else(|| {
                            ClientError::Protocol(format!(
                                "a message for unknown subscription {sub}"
                            ))
                        })?;
                    return Ok(Some(ReceivedMessage {
                        topic,
                        log_time_ns,
                        payload: bytes[13..].to_vec(),
                    }));
                }
                Message::Close(_) => return Err(ClientError::Closed),
                _ => {}
            }
        }
    }

    fn take_operation(&mut self, text: &str) -> Result<(), ClientError> {
        #[derive(Deserialize)]
        struct Operation {
            op: String,
            #[serde(default)]
            channels: Vec<AdvertisedChannel>,
            #[serde(default)]
            name: Option<String>,
        }
        let op: Operation = serde_json::from_str(text)
            .map_err(|e| ClientError::Protocol(format!("{e}: {text}")))?;
        match op.op.as_str() {
            "serverInfo" => self.server_name = op.name,
            "advertise" => {
                for c in op.channels {
                    self.channels.insert(c.id, c);
                }
            }
            _ => {}
        }
        Ok(())
    }

    /// Sends raw bytes as a WebSocket frame of the given kind (tests of bad input).
    pub async fn send_raw(&mut self, message: Message) -> Result<(), ClientError> {
        self.socket
            .send(message)
            .await
            .map_err(|e| ClientError::Socket(Box::new(e)))
    }

    /// Closes the connection.
    pub async fn close(mut self) {
        let _ = self.socket.close(None).await;
    }
}
