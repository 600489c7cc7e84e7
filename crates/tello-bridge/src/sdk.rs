//! The Tello SDK 2.0 client: text commands over UDP, with a timeout on every reply.
//!
//! UDP replies carry no request id, so one command is in flight at a time and replies queued
//! before a request are discarded: a late `ok` for an abandoned attempt is not taken as the
//! answer to the next command.

use std::net::SocketAddr;
use std::time::Duration;

use tokio::net::UdpSocket;

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("no reply from the Tello at {addr} to `{command}` after {attempts} attempts of {timeout:?} each (is this computer on the Tello's Wi-Fi, and is nothing else using it?)")]
    NoReply {
        addr: SocketAddr,
        command: String,
        attempts: u32,
        timeout: Duration,
    },
    #[error("the Tello answered `{reply}` to `{command}`")]
    Refused { command: String, reply: String },
    #[error("UDP: {0}")]
    Io(#[from] std::io::Error),
}

#[derive(Debug, Clone, Copy)]
pub struct Retry {
    pub timeout: Duration,
    pub attempts: u32,
}

/// The command socket. A reader task forwards every datagram from the drone's address to
/// [`SdkClient::replies`], so the node can wait for a reply and still serve everything else.
pub struct SdkClient {
    socket: std::sync::Arc<UdpSocket>,
    tello: SocketAddr,
    replies: tokio::sync::mpsc::Receiver<String>,
    /// Commands sent (all kinds), for diagnostics.
    pub sent: u64,
}

impl SdkClient {
    /// Binds `local` (port 0 for any) and talks to the Tello at `tello`.
    pub async fn bind(local: SocketAddr, tello: SocketAddr) -> std::io::Result<Self> {
        let socket = std::sync::Arc::new(UdpSocket::bind(local).await?);
        let (tx, replies) = tokio::sync::mpsc::channel(16);
        let reader = socket.clone();
        tokio::spawn(async move {
            let mut buf = [0u8; 1024];
            while let Ok((n, from)) = reader.recv_from(&mut buf).await {
                if from.ip() != tello.ip() {
                    continue; // not our drone
                }
                let text = String::from_utf8_lossy(&buf[..n]).trim().to_owned();
                if tx.try_send(text).is_err() && tx.is_closed() {
                    break;
                }
            }
        });
        Ok(Self {
            socket,
            tello,
            replies,
            sent: 0,
        })
    }

    pub fn tello(&self) -> SocketAddr {
        self.tello
    }

    /// Forgets replies nobody waited for (late answers to abandoned attempts).
    pub fn drain(&mut self) {
        while self.replies.try_recv().is_ok() {}
    }

    /// Sends a command without waiting for its reply.
    pub async fn send(&mut self, command: &str) -> Result<(), LinkError> {
        self.socket.send_to(command.as_bytes(), self.tello).await?;
        self.sent += 1;
        Ok(())
    }

    /// The next reply, waiting for one.
    pub async fn next_reply(&mut self) -> Option<String> {
        self.replies.recv().await
    }

    /// Sends `command` and returns the reply, retrying on silence.
    pub async fn request(&mut self, command: &str, retry: Retry) -> Result<String, LinkError> {
        for _ in 0..retry.attempts.max(1) {
            self.drain();
            self.send(command).await?;
            if let Ok(Some(reply)) = tokio::time::timeout(retry.timeout, self.replies.recv()).await
            {
                return Ok(reply);
            }
        }
        Err(LinkError::NoReply {
            addr: self.tello,
            command: command.to_owned(),
            attempts: retry.attempts.max(1),
            timeout: retry.timeout,
        })
    }

    /// Sends a control command and requires `ok`.
    pub async fn control(&mut self, command: &str, retry: Retry) -> Result<(), LinkError> {
        let reply = self.request(command, retry).await?;
        if reply.eq_ignore_ascii_case("ok") {
            Ok(())
        } else {
            Err(LinkError::Refused {
                command: command.to_owned(),
                reply,
            })
        }
    }

    /// Sends stick positions; the drone does not answer these.
    pub async fn rc(&mut self, rc: [i32; 4]) -> Result<(), LinkError> {
        self.send(&format!("rc {} {} {} {}", rc[0], rc[1], rc[2], rc[3]))
            .await
    }
}
