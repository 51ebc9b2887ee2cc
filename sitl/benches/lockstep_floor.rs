//! The floor under the lockstep's speed: one tick is one datagram out (the
//! sample) and one back (the answer) between two processes, so 1 ms over
//! the bare round trip bounds the speed factor whatever either side
//! computes. Measured here between two threads (the same kernel path:
//! loopback UDP and a cross-core wake-up), with the answering side as the
//! daemon has it (a tokio current-thread task) and as plain blocking
//! sockets, and the asking side as the SITL has it (poll, then recv).

use criterion::{criterion_group, criterion_main, Criterion};
use std::net::UdpSocket;
use std::os::fd::AsRawFd;

const SAMPLE: usize = 250; // a tick's telemetry datagram, about
const ANSWER: usize = 60; // SET_ATTITUDE_TARGET

fn pair() -> (UdpSocket, UdpSocket) {
    let a = UdpSocket::bind("127.0.0.1:0").unwrap();
    let b = UdpSocket::bind("127.0.0.1:0").unwrap();
    a.connect(b.local_addr().unwrap()).unwrap();
    b.connect(a.local_addr().unwrap()).unwrap();
    (a, b)
}

/// The SITL's wait: poll until readable, then read.
fn ask(sock: &UdpSocket, out: &[u8], buf: &mut [u8]) {
    sock.send(out).unwrap();
    let mut p = libc::pollfd {
        fd: sock.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd for a socket we own.
    unsafe { libc::poll(&mut p, 1, 1000) };
    sock.recv(buf).unwrap();
}

fn bench(c: &mut Criterion) {
    let out = [1u8; SAMPLE];
    let mut buf = [0u8; 1500];

    let (sitl, daemon) = pair();
    sitl.set_nonblocking(true).unwrap();
    let echo = std::thread::spawn(move || {
        let mut b = [0u8; 1500];
        while let Ok(n) = daemon.recv(&mut b) {
            if n == 1 {
                break;
            }
            daemon.send(&b[..ANSWER]).unwrap();
        }
    });
    c.bench_function("round trip: blocking thread answers", |b| {
        b.iter(|| ask(&sitl, &out, &mut buf))
    });
    sitl.send(&[0]).unwrap();
    echo.join().unwrap();

    let (sitl, daemon) = pair();
    sitl.set_nonblocking(true).unwrap();
    daemon.set_nonblocking(true).unwrap();
    let echo = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let s = tokio::net::UdpSocket::from_std(daemon).unwrap();
            let mut b = [0u8; 1500];
            while let Ok(n) = s.recv(&mut b).await {
                if n == 1 {
                    break;
                }
                s.send(&b[..ANSWER]).await.unwrap();
            }
        })
    });
    c.bench_function("round trip: tokio current-thread task answers", |b| {
        b.iter(|| ask(&sitl, &out, &mut buf))
    });
    sitl.send(&[0]).unwrap();
    echo.join().unwrap();
}

criterion_group!(benches, bench);
criterion_main!(benches);
