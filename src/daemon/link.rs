//! UDP MAVLink endpoints. `udpin:host:port` binds and answers the peers that
//! wrote to it; `udpout:host:port` sends to that address from an ephemeral port.

use aeromanip::mav::{encode, Decoder, MavHeader, MavMessage};
use anyhow::{bail, Context, Result};
use std::net::SocketAddr;
use tokio::net::UdpSocket;

pub struct Endpoint {
    pub sock: UdpSocket,
    /// Fixed destination (udpout) or none until a peer writes (udpin).
    pub fixed: Option<SocketAddr>,
    pub peers: Vec<SocketAddr>,
    pub decoder: Decoder,
    pub description: String,
}

impl Endpoint {
    pub async fn open(addr: &str) -> Result<Endpoint> {
        let (kind, rest) = addr
            .split_once(':')
            .context("address needs a kind: udpin:, udpout:")?;
        let target: SocketAddr = rest
            .parse()
            .with_context(|| format!("{addr}: not host:port"))?;
        match kind {
            "udpin" => {
                let sock = UdpSocket::bind(target)
                    .await
                    .with_context(|| format!("{addr}: cannot bind"))?;
                let local = sock.local_addr()?;
                Ok(Endpoint {
                    sock,
                    fixed: None,
                    peers: Vec::new(),
                    decoder: Decoder::default(),
                    description: format!("listening on udp {local}"),
                })
            }
            "udpout" => {
                let sock = UdpSocket::bind("0.0.0.0:0")
                    .await
                    .context("cannot bind an ephemeral port")?;
                let local = sock.local_addr()?;
                Ok(Endpoint {
                    sock,
                    fixed: Some(target),
                    peers: Vec::new(),
                    decoder: Decoder::default(),
                    description: format!("sending to udp {target} from {local}"),
                })
            }
            "serial" => {
                bail!("{addr}: serial FCU links are not implemented yet (udpin:/udpout: only)")
            }
            _ => bail!("{addr}: unknown kind {kind:?} (udpin, udpout)"),
        }
    }

    /// Receive one datagram and decode it; remembers the sender as a peer.
    pub async fn recv(
        &mut self,
        buf: &mut [u8],
    ) -> std::io::Result<(SocketAddr, Vec<(MavHeader, MavMessage)>)> {
        let (n, from) = self.sock.recv_from(buf).await?;
        if !self.peers.contains(&from) {
            tracing::info!(peer = %from, link = %self.description, "new peer");
            self.peers.push(from);
        }
        Ok((from, self.decoder.decode(&buf[..n])))
    }

    /// Send to the fixed destination and every peer heard from.
    pub async fn send(&self, header: MavHeader, msg: &MavMessage) {
        let bytes = encode(header, msg);
        if let Some(t) = self.fixed {
            let _ = self.sock.send_to(&bytes, t).await;
        }
        for p in &self.peers {
            if Some(*p) != self.fixed {
                let _ = self.sock.send_to(&bytes, p).await;
            }
        }
    }
}
