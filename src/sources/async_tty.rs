//! A serial port (or pty) as a tokio `AsyncRead + AsyncWrite`, for
//! tokio-modbus's RTU client. The port is configured (8 data bits, the
//! configured parity and stop bits, baud, raw) by the `serialport` crate, then its file descriptor is driven non-blocking
//! through tokio's reactor.

use crate::config::{Parity, StopBits};
use std::fs::File;
use std::io::{self, Read, Write};
use std::os::fd::{FromRawFd, IntoRawFd};
use std::path::Path;
use std::pin::Pin;
use std::task::{Context, Poll};
use tokio::io::unix::AsyncFd;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};

pub(crate) struct AsyncTty {
    fd: AsyncFd<File>,
}

impl AsyncTty {
    /// Opens `path` as 8 data bits, `parity`, `stop_bits` at `baud`, and
    /// warns when the driver reports another framing (tcgetattr after
    /// tcsetattr): a USB adapter without odd parity, or a pty, whose Linux
    /// driver clears PARENB whatever is asked.
    pub fn open(
        path: &Path,
        baud: u32,
        parity: Parity,
        stop_bits: StopBits,
    ) -> io::Result<AsyncTty> {
        use serialport::SerialPort;
        let want = (serial_parity(parity), serial_stop_bits(stop_bits));
        let port = serialport::new(path.to_string_lossy(), baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(want.0)
            .stop_bits(want.1)
            .open_native()
            .map_err(io::Error::other)?;
        if let (Ok(p), Ok(s)) = (port.parity(), port.stop_bits()) {
            if (p, s) != want {
                tracing::warn!(
                    path = %path.display(),
                    "the serial driver did not take the framing: asked for parity {:?} and {:?} stop bits, it reports {p:?} and {s:?} (a pty carries no parity)",
                    want.0,
                    want.1
                );
            }
        }
        let raw = port.into_raw_fd();
        // SAFETY: `into_raw_fd` hands over sole ownership of a valid, open
        // descriptor; wrapping it in a `File` makes that File its only owner.
        let file = unsafe { File::from_raw_fd(raw) };
        set_nonblocking(&file)?;
        // SAFETY: the `File` owns its descriptor for as long as the AsyncFd
        // holds it, so the fd stays valid and open until deregistration.
        let fd = unsafe { AsyncFd::register(file) }.map_err(|e| io::Error::other(e.to_string()))?;
        Ok(AsyncTty { fd })
    }
}

fn serial_parity(p: Parity) -> serialport::Parity {
    match p {
        Parity::None => serialport::Parity::None,
        Parity::Even => serialport::Parity::Even,
        Parity::Odd => serialport::Parity::Odd,
    }
}

fn serial_stop_bits(s: StopBits) -> serialport::StopBits {
    match s {
        StopBits::One => serialport::StopBits::One,
        StopBits::Two => serialport::StopBits::Two,
    }
}

fn set_nonblocking(f: &File) -> io::Result<()> {
    crate::util::unix::add_fd_flag(f, crate::util::unix::FdFlag::NonBlocking)
}

impl AsyncRead for AsyncTty {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        loop {
            let mut guard = match self.fd.poll_read_ready(cx) {
                Poll::Ready(g) => g?,
                Poll::Pending => return Poll::Pending,
            };
            let unfilled = buf.initialize_unfilled();
            match guard.try_io(|inner| inner.get_ref().read(unfilled)) {
                Ok(Ok(n)) => {
                    buf.advance(n);
                    return Poll::Ready(Ok(()));
                }
                Ok(Err(e)) => return Poll::Ready(Err(e)),
                Err(_would_block) => continue,
            }
        }
    }
}

impl AsyncWrite for AsyncTty {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        data: &[u8],
    ) -> Poll<io::Result<usize>> {
        loop {
            let mut guard = match self.fd.poll_write_ready(cx) {
                Poll::Ready(g) => g?,
                Poll::Pending => return Poll::Pending,
            };
            match guard.try_io(|inner| inner.get_ref().write(data)) {
                Ok(r) => return Poll::Ready(r),
                Err(_would_block) => continue,
            }
        }
    }

    fn poll_flush(self: Pin<&mut Self>, _cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Poll::Ready(Ok(()))
    }

    fn poll_shutdown(self: Pin<&mut Self>, _cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Poll::Ready(Ok(()))
    }
}
