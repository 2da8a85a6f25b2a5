//! The operator's keyboard on a terminal: `space` takes over or hands back (according to who
//! is in control when the key is seen), `e` is the e-stop, `s` / `f` end the episode as a
//! success / failure. Upper case works too. `Ctrl-C` is an e-stop as well: the terminal is in
//! raw mode, so it does not kill the process (which would leave the arms without a controlled
//! stop and the terminal without echo); the runtime decides what follows an e-stop.
//!
//! [`KeyboardOperator::terminal`] puts standard input in raw mode (no line buffering, no echo,
//! no signal keys; output processing is left on so that status lines and logs print as usual)
//! and reads it on its own thread, which parses keys and sends them down a channel; `poll`
//! only drains the channel and never blocks. The terminal is restored when the operator is
//! dropped, and by a panic hook if anything panics while it is in raw mode (even on another
//! thread, or with `panic = "abort"`). A panic the process survives (one caught on another
//! thread) would otherwise leave the keyboard line-buffered, so the reader thread puts raw
//! mode back 200 ms after the hook ran; dropping the operator restores the terminal for good. [`KeyboardOperator::from_reader`] runs the same thread
//! on any byte stream (tests, a serial pendant, a pipe).
//!
//! Escape sequences (arrow and function keys: `ESC [ ... final`, `ESC O x`, `ESC x`) and
//! non-ASCII bytes are ignored, so that no key but the four above and `Ctrl-C` can command.
//!
//! A keyboard that goes away (end of input, the terminal hung up, a read error) can no longer
//! e-stop or take over: the next `poll` hands control to the operator (`TakeOver`, if the
//! policy is in control) and [`KeyboardOperator::lost`] says why.

use super::{OperatorCommand, OperatorInput, OperatorView, Outcome};
use crate::rig::Authority;
use std::io::Read;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;

/// A key that means something to the intervention loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Key {
    /// Space bar: take over / hand back.
    Space,
    /// `e`: e-stop.
    E,
    /// `s`: the episode succeeded.
    S,
    /// `f`: the episode failed.
    F,
    /// `Ctrl-C` (byte 0x03): e-stop.
    Interrupt,
}

/// The command of a key, given who is in control when it is seen.
pub fn key_command(key: Key, authority: Authority) -> OperatorCommand {
    match key {
        Key::Space => match authority {
            Authority::Policy => OperatorCommand::TakeOver,
            Authority::Operator => OperatorCommand::HandBack,
        },
        Key::E | Key::Interrupt => OperatorCommand::EStop,
        Key::S => OperatorCommand::End {
            outcome: Outcome::Success,
        },
        Key::F => OperatorCommand::End {
            outcome: Outcome::Failure,
        },
    }
}

/// The commands of keys pressed in this order, starting under `authority`: each take-over or
/// hand-back moves the authority the next space toggles from (two spaces between polls take
/// over and hand back).
pub fn commands_for(keys: &[Key], mut authority: Authority, out: &mut Vec<OperatorCommand>) {
    for &k in keys {
        let c = key_command(k, authority);
        match c {
            OperatorCommand::TakeOver => authority = Authority::Operator,
            OperatorCommand::HandBack => authority = Authority::Policy,
            _ => {}
        }
        out.push(c);
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
enum ParseState {
    #[default]
    Ground,
    /// After ESC.
    Escape,
    /// After `ESC [`: parameters until a final byte 0x40..=0x7E.
    Csi,
    /// After `ESC O` (SS3): one more byte.
    Ss3,
}

/// Turns terminal bytes into [`Key`]s (see the module docs for what is ignored).
#[derive(Debug, Clone, Default)]
pub struct KeyParser {
    state: ParseState,
}

impl KeyParser {
    /// A parser in its ground state.
    pub fn new() -> Self {
        Self::default()
    }

    /// Parses one read's worth of bytes. A lone ESC at the end of a read is the Escape key
    /// (terminals send a sequence in one write), so it does not swallow the next key; a
    /// sequence split inside its parameters is continued.
    pub fn feed(&mut self, bytes: &[u8], out: &mut Vec<Key>) {
        for &b in bytes {
            self.state = match (self.state, b) {
                (ParseState::Ground, 0x1b) => ParseState::Escape,
                (ParseState::Ground, b) => {
                    match b {
                        b' ' => out.push(Key::Space),
                        b'e' | b'E' => out.push(Key::E),
                        b's' | b'S' => out.push(Key::S),
                        b'f' | b'F' => out.push(Key::F),
                        0x03 => out.push(Key::Interrupt),
                        _ => {}
                    }
                    ParseState::Ground
                }
                (ParseState::Escape, b'[') => ParseState::Csi,
                (ParseState::Escape, b'O') => ParseState::Ss3,
                (ParseState::Escape, 0x1b) => ParseState::Escape,
                // Alt-x (ESC x): ignored.
                (ParseState::Escape, _) => ParseState::Ground,
                (ParseState::Csi, 0x40..=0x7e) => ParseState::Ground,
                (ParseState::Csi, _) => ParseState::Csi,
                (ParseState::Ss3, _) => ParseState::Ground,
            };
        }
        if self.state == ParseState::Escape {
            self.state = ParseState::Ground;
        }
    }
}

enum Event {
    Keys(Vec<Key>),
    Lost(String),
}

/// Keyboard commands from a terminal or a byte stream (see the module docs).
pub struct KeyboardOperator {
    rx: Receiver<Event>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    /// Joined on drop (the terminal reader wakes up every few tens of ms); a generic reader's
    /// thread is left to end with its stream.
    join_on_drop: bool,
    #[cfg(unix)]
    terminal: Option<raw::RawMode>,
    keys: Vec<Key>,
    lost: Option<String>,
    lost_reported: bool,
}

impl KeyboardOperator {
    /// The keys on standard input, which must be a terminal; it is in raw mode until the
    /// operator is dropped.
    #[cfg(unix)]
    pub fn terminal() -> std::io::Result<Self> {
        Self::on_terminal_fd(libc::STDIN_FILENO)
    }

    /// The keys on the terminal open at `fd` (standard input for [`Self::terminal`]; a pty in
    /// tests). The descriptor must stay open while the operator lives.
    #[cfg(unix)]
    pub fn on_terminal_fd(fd: std::os::fd::RawFd) -> std::io::Result<Self> {
        // SAFETY: isatty only inspects the descriptor.
        if unsafe { libc::isatty(fd) } != 1 {
            return Err(std::io::Error::other(format!(
                "the keyboard operator needs a terminal, and descriptor {fd} is not one \
                 (run in a terminal, not with standard input redirected)"
            )));
        }
        // Counted before raw mode begins, not when the thread first runs: a panic between the
        // two (a loaded machine can start the thread late) would otherwise go unnoticed and
        // the terminal would stay restored.
        let hooks_seen = raw::hooks_ran();
        let mode = raw::RawMode::enter(fd)?;
        let (tx, rx) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let modes = mode.modes();
        let thread = std::thread::Builder::new()
            .name("keyboard".into())
            .spawn(move || raw::read_loop(fd, modes, hooks_seen, &s, &tx))?;
        Ok(Self::with(rx, stop, thread, true, Some(mode)))
    }

    /// The keys in a byte stream, read on a thread (blocking reads are fine: `poll` never
    /// waits for them). The thread ends at the end of the stream.
    pub fn from_reader<R: Read + Send + 'static>(mut reader: R) -> Self {
        let (tx, rx) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::Builder::new()
            .name("keyboard".into())
            .spawn(move || {
                let mut parser = KeyParser::new();
                let mut buf = [0u8; 64];
                while !s.load(Ordering::Relaxed) {
                    match reader.read(&mut buf) {
                        Ok(0) => {
                            let _ = tx.send(Event::Lost("end of input".into()));
                            return;
                        }
                        Ok(n) => {
                            if !send_keys(&mut parser, &buf[..n], &tx) {
                                return;
                            }
                        }
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => {
                            let _ = tx.send(Event::Lost(format!("read error: {e}")));
                            return;
                        }
                    }
                }
            })
            .expect("spawn the keyboard thread");
        Self::with(rx, stop, thread, false, None)
    }

    fn with(
        rx: Receiver<Event>,
        stop: Arc<AtomicBool>,
        thread: JoinHandle<()>,
        join_on_drop: bool,
        #[cfg(unix)] terminal: Option<raw::RawMode>,
        #[cfg(not(unix))] _terminal: Option<()>,
    ) -> Self {
        KeyboardOperator {
            rx,
            stop,
            thread: Some(thread),
            join_on_drop,
            #[cfg(unix)]
            terminal,
            keys: Vec::new(),
            lost: None,
            lost_reported: false,
        }
    }

    /// Why the keyboard stopped delivering, once it has.
    pub fn lost(&self) -> Option<&str> {
        self.lost.as_deref()
    }

    /// One line for the operator.
    pub fn help() -> &'static str {
        "keys: space = take over / hand back, e = e-stop, s = success, f = failure"
    }
}

/// Parses and sends; false when the receiving side is gone.
fn send_keys(parser: &mut KeyParser, bytes: &[u8], tx: &Sender<Event>) -> bool {
    let mut keys = Vec::new();
    parser.feed(bytes, &mut keys);
    keys.is_empty() || tx.send(Event::Keys(keys)).is_ok()
}

impl OperatorInput for KeyboardOperator {
    fn poll(&mut self, view: &OperatorView, out: &mut Vec<OperatorCommand>) {
        self.keys.clear();
        loop {
            match self.rx.try_recv() {
                Ok(Event::Keys(k)) => self.keys.extend(k),
                Ok(Event::Lost(why)) => {
                    tracing::error!(reason = %why, "keyboard lost; the operator takes over");
                    self.lost = Some(why);
                }
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    if self.lost.is_none() {
                        self.lost = Some("the keyboard thread ended".into());
                    }
                    break;
                }
            }
        }
        let start = out.len();
        commands_for(&self.keys, view.authority, out);
        if self.lost.is_some() && !self.lost_reported {
            self.lost_reported = true;
            // Who is in control after this poll's own commands.
            let mut authority = view.authority;
            for c in &out[start..] {
                match c {
                    OperatorCommand::TakeOver => authority = Authority::Operator,
                    OperatorCommand::HandBack => authority = Authority::Policy,
                    _ => {}
                }
            }
            if authority == Authority::Policy {
                out.push(OperatorCommand::TakeOver);
            }
        }
    }
}

impl Drop for KeyboardOperator {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            if self.join_on_drop {
                let _ = t.join();
            }
        }
        #[cfg(unix)]
        drop(self.terminal.take());
    }
}

/// Raw mode on a unix terminal with termios, restored on drop and by a panic hook.
#[cfg(unix)]
mod raw {
    use super::{send_keys, Event, KeyParser};
    use std::os::fd::RawFd;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::sync::mpsc::Sender;
    use std::sync::{Mutex, Once};
    use std::time::{Duration, Instant};

    /// Terminals in raw mode and their settings before: what the panic hook restores.
    static SAVED: Mutex<Vec<(RawFd, libc::termios)>> = Mutex::new(Vec::new());
    static HOOK: Once = Once::new();
    /// How many times the panic hook restored terminals.
    static HOOK_RAN: AtomicU64 = AtomicU64::new(0);
    /// How long after a panic a still-running keyboard thread puts raw mode back.
    const REARM_AFTER: Duration = Duration::from_millis(200);

    /// A terminal's settings before raw mode, and in raw mode.
    #[derive(Clone, Copy)]
    pub(super) struct Modes {
        saved: libc::termios,
        raw: libc::termios,
    }

    /// Raw mode again after a panic hook restored the terminal (unless it was restored by
    /// the operator's drop, which stops this thread first).
    fn rearm(fd: RawFd, modes: &Modes) {
        let mut saved = SAVED.lock().unwrap_or_else(|e| e.into_inner());
        if !saved.iter().any(|(f, _)| *f == fd) {
            saved.push((fd, modes.saved));
            // SAFETY: tcsetattr reads the termios we own.
            unsafe { libc::tcsetattr(fd, libc::TCSANOW, &modes.raw) };
        }
    }

    fn restore(fd: RawFd) {
        let mut saved = SAVED.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(i) = saved.iter().position(|(f, _)| *f == fd) {
            let (_, t) = saved.swap_remove(i);
            // SAFETY: tcsetattr reads the termios we saved from this descriptor.
            unsafe { libc::tcsetattr(fd, libc::TCSANOW, &t) };
        }
    }

    fn restore_all() {
        // try_lock: a panic while the lock is held must not deadlock the hook.
        if let Ok(mut saved) = SAVED.try_lock() {
            for (fd, t) in saved.drain(..) {
                // SAFETY: as in `restore`.
                unsafe { libc::tcsetattr(fd, libc::TCSANOW, &t) };
            }
        }
    }

    pub(super) struct RawMode {
        fd: RawFd,
        modes: Modes,
    }

    impl RawMode {
        pub(super) fn enter(fd: RawFd) -> std::io::Result<RawMode> {
            // SAFETY: termios is plain data; tcgetattr fills it.
            let mut t: libc::termios = unsafe { std::mem::zeroed() };
            if unsafe { libc::tcgetattr(fd, &mut t) } != 0 {
                return Err(std::io::Error::last_os_error());
            }
            HOOK.call_once(|| {
                let previous = std::panic::take_hook();
                std::panic::set_hook(Box::new(move |info| {
                    restore_all();
                    HOOK_RAN.fetch_add(1, Ordering::SeqCst);
                    previous(info);
                }));
            });
            {
                let mut saved = SAVED.lock().unwrap_or_else(|e| e.into_inner());
                if saved.iter().any(|(f, _)| *f == fd) {
                    return Err(std::io::Error::other(format!(
                        "descriptor {fd} is already read by a keyboard operator"
                    )));
                }
                saved.push((fd, t));
            }
            let mut r = t;
            r.c_lflag &= !(libc::ICANON | libc::ECHO | libc::ISIG | libc::IEXTEN);
            r.c_iflag &= !(libc::IXON | libc::ICRNL | libc::INLCR | libc::IGNCR);
            r.c_cc[libc::VMIN] = 1;
            r.c_cc[libc::VTIME] = 0;
            // SAFETY: tcsetattr reads the termios we own.
            if unsafe { libc::tcsetattr(fd, libc::TCSANOW, &r) } != 0 {
                let e = std::io::Error::last_os_error();
                restore(fd);
                return Err(e);
            }
            Ok(RawMode {
                fd,
                modes: Modes { saved: t, raw: r },
            })
        }

        pub(super) fn modes(&self) -> Modes {
            self.modes
        }
    }

    impl Drop for RawMode {
        fn drop(&mut self) {
            restore(self.fd);
        }
    }

    /// How many times the panic hook has run so far.
    pub(super) fn hooks_ran() -> u64 {
        HOOK_RAN.load(Ordering::SeqCst)
    }

    /// Reads the terminal until told to stop, waking every 20 ms to check (and to put raw
    /// mode back after a panic the process survived, counting from `hooks_seen` hook runs).
    pub(super) fn read_loop(
        fd: RawFd,
        modes: Modes,
        mut hooks_seen: u64,
        stop: &AtomicBool,
        tx: &Sender<Event>,
    ) {
        let mut parser = KeyParser::new();
        let mut buf = [0u8; 64];
        let mut hook_at: Option<Instant> = None;
        while !stop.load(Ordering::Relaxed) {
            let h = HOOK_RAN.load(Ordering::SeqCst);
            if h != hooks_seen {
                hooks_seen = h;
                hook_at = Some(Instant::now());
            }
            if hook_at.is_some_and(|t| t.elapsed() >= REARM_AFTER) {
                hook_at = None;
                rearm(fd, &modes);
            }
            let mut p = libc::pollfd {
                fd,
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one pollfd we own.
            let r = unsafe { libc::poll(&mut p, 1, 20) };
            if r < 0 {
                let e = std::io::Error::last_os_error();
                if e.kind() == std::io::ErrorKind::Interrupted {
                    continue;
                }
                let _ = tx.send(Event::Lost(format!("poll: {e}")));
                return;
            }
            if r == 0 {
                continue;
            }
            if p.revents & (libc::POLLHUP | libc::POLLERR | libc::POLLNVAL) != 0
                && p.revents & libc::POLLIN == 0
            {
                let _ = tx.send(Event::Lost("the terminal hung up".into()));
                return;
            }
            // SAFETY: reads into our buffer, at most its length.
            let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
            if n < 0 {
                let e = std::io::Error::last_os_error();
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::Interrupted | std::io::ErrorKind::WouldBlock
                ) {
                    continue;
                }
                let _ = tx.send(Event::Lost(format!("read: {e}")));
                return;
            }
            if n == 0 {
                let _ = tx.send(Event::Lost("the terminal closed".into()));
                return;
            }
            if !send_keys(&mut parser, &buf[..n as usize], tx) {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    fn view(authority: Authority) -> OperatorView {
        OperatorView {
            time: Duration::ZERO,
            episode_time: Duration::ZERO,
            authority,
            step: 0,
        }
    }

    const SUCCESS: OperatorCommand = OperatorCommand::End {
        outcome: Outcome::Success,
    };
    const FAILURE: OperatorCommand = OperatorCommand::End {
        outcome: Outcome::Failure,
    };

    #[test]
    fn keys_map_to_commands_by_authority() {
        use Authority::*;
        use OperatorCommand::*;
        let table = [
            (Key::Space, Policy, TakeOver),
            (Key::Space, Operator, HandBack),
            (Key::E, Policy, EStop),
            (Key::E, Operator, EStop),
            (Key::Interrupt, Policy, EStop),
            (Key::S, Operator, SUCCESS),
            (Key::S, Policy, SUCCESS),
            (Key::F, Policy, FAILURE),
            (Key::F, Operator, FAILURE),
        ];
        for (k, a, c) in table {
            assert_eq!(key_command(k, a), c, "{k:?} under {a:?}");
        }
    }

    #[test]
    fn spaces_toggle_from_the_authority_they_leave() {
        let mut out = Vec::new();
        commands_for(
            &[Key::Space, Key::Space, Key::Space],
            Authority::Policy,
            &mut out,
        );
        use OperatorCommand::*;
        assert_eq!(out, [TakeOver, HandBack, TakeOver]);
        out.clear();
        commands_for(
            &[Key::Space, Key::E, Key::Space],
            Authority::Operator,
            &mut out,
        );
        assert_eq!(out, [HandBack, EStop, TakeOver]);
    }

    fn parse(chunks: &[&[u8]]) -> Vec<Key> {
        let mut p = KeyParser::new();
        let mut out = Vec::new();
        for c in chunks {
            p.feed(c, &mut out);
        }
        out
    }

    #[test]
    fn parser_reads_the_four_keys_and_ignores_everything_else() {
        use Key::*;
        assert_eq!(parse(&[b" esfESF"]), [Space, E, S, F, E, S, F]);
        assert_eq!(parse(&[b"\x03"]), [Interrupt]);
        // Letters that mean nothing, newline, tab, UTF-8 (e acute is C3 A9), DEL.
        assert_eq!(parse(&[b"qx\r\n\t\xc3\xa9\x7f"]), []);
        // Arrow up (CSI A), F4 (SS3 S), F5 (CSI 15~), Alt-s (ESC s), Shift-F6 (CSI 17;2~).
        assert_eq!(
            parse(&[b"\x1b[A\x1bOS\x1b[15~\x1bs\x1b[17;2~ "]),
            [Space],
            "only the final space is a key"
        );
        // A CSI sequence split over two reads is continued, not misread ("S" final byte of
        // "ESC [ 1 ; 5 S").
        assert_eq!(parse(&[b"\x1b[1;", b"5S", b"s"]), [S]);
        // A lone Escape key at the end of a read does not swallow the next key.
        assert_eq!(parse(&[b"\x1b", b" "]), [Space]);
    }

    fn poll_until(op: &mut KeyboardOperator, a: Authority, n: usize) -> Vec<OperatorCommand> {
        let t = Instant::now();
        let mut out = Vec::new();
        while out.len() < n {
            assert!(t.elapsed() < Duration::from_secs(5), "got only {out:?}");
            op.poll(&view(a), &mut out);
            std::thread::sleep(Duration::from_millis(1));
        }
        out
    }

    #[test]
    fn injected_bytes_reach_poll_through_the_thread() {
        let (reader, mut writer) = std::io::pipe().unwrap();
        let mut op = KeyboardOperator::from_reader(reader);
        // Nothing typed: poll returns at once, empty, while the thread is blocked in read.
        let t = Instant::now();
        let mut out = Vec::new();
        op.poll(&view(Authority::Policy), &mut out);
        assert!(out.is_empty() && t.elapsed() < Duration::from_millis(500));

        use std::io::Write;
        writer.write_all(b" ").unwrap();
        assert_eq!(
            poll_until(&mut op, Authority::Policy, 1),
            [OperatorCommand::TakeOver]
        );
        // The loop switched: the same key now hands back.
        writer.write_all(b" ").unwrap();
        assert_eq!(
            poll_until(&mut op, Authority::Operator, 1),
            [OperatorCommand::HandBack]
        );
        writer.write_all(b"\x1b[Bs").unwrap();
        assert_eq!(poll_until(&mut op, Authority::Policy, 1), [SUCCESS]);
        assert!(op.lost().is_none());

        // The keyboard goes away under policy authority: the operator takes over, once.
        drop(writer);
        assert_eq!(
            poll_until(&mut op, Authority::Policy, 1),
            [OperatorCommand::TakeOver]
        );
        assert_eq!(op.lost(), Some("end of input"));
        let mut out = Vec::new();
        op.poll(&view(Authority::Operator), &mut out);
        op.poll(&view(Authority::Policy), &mut out);
        assert!(out.is_empty(), "{out:?}");
    }

    #[test]
    fn losing_the_keyboard_under_operator_authority_changes_nothing() {
        let mut op = KeyboardOperator::from_reader(std::io::Cursor::new(b"f".to_vec()));
        let t = Instant::now();
        while op.lost().is_none() {
            assert!(t.elapsed() < Duration::from_secs(5));
            let mut out = Vec::new();
            op.poll(&view(Authority::Operator), &mut out);
            if !out.is_empty() {
                assert_eq!(out, [FAILURE]);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// A pseudo-terminal pair: (master, slave).
    #[cfg(target_os = "linux")]
    fn pty() -> (std::fs::File, std::fs::File) {
        use std::os::fd::FromRawFd;
        // SAFETY: standard pty allocation; the descriptors are owned by the Files.
        unsafe {
            let m = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
            assert!(m >= 0, "posix_openpt");
            assert_eq!(libc::grantpt(m), 0);
            assert_eq!(libc::unlockpt(m), 0);
            let name = std::ffi::CStr::from_ptr(libc::ptsname(m)).to_owned();
            let s = libc::open(name.as_ptr(), libc::O_RDWR | libc::O_NOCTTY);
            assert!(s >= 0, "open {name:?}");
            (std::fs::File::from_raw_fd(m), std::fs::File::from_raw_fd(s))
        }
    }

    /// The pty tests run one at a time: a panic anywhere restores every raw terminal.
    #[cfg(target_os = "linux")]
    static PTY: std::sync::Mutex<()> = std::sync::Mutex::new(());

    #[cfg(target_os = "linux")]
    fn lflag_fd(fd: std::os::fd::RawFd) -> libc::tcflag_t {
        // SAFETY: termios is plain data; tcgetattr fills it.
        unsafe {
            let mut t: libc::termios = std::mem::zeroed();
            assert_eq!(libc::tcgetattr(fd, &mut t), 0);
            t.c_lflag
        }
    }

    #[cfg(target_os = "linux")]
    fn lflag(f: &std::fs::File) -> libc::tcflag_t {
        use std::os::fd::AsRawFd;
        lflag_fd(f.as_raw_fd())
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn terminal_mode_is_raw_while_reading_and_restored_on_drop() {
        use std::io::Write;
        use std::os::fd::AsRawFd;
        let _one = PTY.lock().unwrap_or_else(|e| e.into_inner());
        let (mut master, slave) = pty();
        let before = lflag(&slave);
        assert!(before & libc::ICANON != 0 && before & libc::ECHO != 0);
        let mut op = KeyboardOperator::on_terminal_fd(slave.as_raw_fd()).unwrap();
        // (A panic of another test restores every raw terminal for 200 ms: wait for raw mode.)
        let t = Instant::now();
        while lflag(&slave) & (libc::ICANON | libc::ECHO | libc::ISIG) != 0 {
            assert!(t.elapsed() < Duration::from_secs(5), "not in raw mode");
            std::thread::sleep(Duration::from_millis(5));
        }
        // A second reader of the same terminal is refused.
        let e = KeyboardOperator::on_terminal_fd(slave.as_raw_fd())
            .err()
            .unwrap();
        assert!(e.to_string().contains("already read"), "{e}");
        // Keys arrive without a newline (no line buffering); Ctrl-C is a key, not a signal.
        master.write_all(b"e\x03").unwrap();
        assert_eq!(
            poll_until(&mut op, Authority::Policy, 2),
            [OperatorCommand::EStop, OperatorCommand::EStop]
        );
        drop(op);
        assert_eq!(lflag(&slave), before);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_panic_restores_the_terminal() {
        use std::os::fd::AsRawFd;
        let _one = PTY.lock().unwrap_or_else(|e| e.into_inner());
        let (_master, slave) = pty();
        let before = lflag(&slave);
        let fd = slave.as_raw_fd();
        let r = std::thread::spawn(move || {
            let mode = raw::RawMode::enter(fd).unwrap();
            assert_eq!(lflag_fd(fd) & libc::ICANON, 0);
            // Leak it: only the panic hook can restore the terminal now.
            std::mem::forget(mode);
            panic!("boom");
        })
        .join();
        assert!(r.is_err());
        assert_eq!(lflag(&slave), before);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_survived_panic_gives_raw_mode_back_until_drop() {
        use std::os::fd::AsRawFd;
        let _one = PTY.lock().unwrap_or_else(|e| e.into_inner());
        let (_master, slave) = pty();
        let before = lflag(&slave);
        let op = KeyboardOperator::on_terminal_fd(slave.as_raw_fd()).unwrap();
        // A panic caught elsewhere: the hook restores the terminal at once...
        let r = std::thread::spawn(|| panic!("caught elsewhere")).join();
        assert!(r.is_err());
        assert_eq!(lflag(&slave), before);
        // ...and the keyboard thread, still running, makes it raw again.
        let t = Instant::now();
        while lflag(&slave) & libc::ICANON != 0 {
            assert!(
                t.elapsed() < Duration::from_secs(5),
                "raw mode not restored"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        drop(op);
        assert_eq!(lflag(&slave), before);
    }

    #[cfg(unix)]
    #[test]
    fn a_non_terminal_is_refused_clearly() {
        let (r, _w) = std::io::pipe().unwrap();
        use std::os::fd::AsRawFd;
        let e = KeyboardOperator::on_terminal_fd(r.as_raw_fd())
            .err()
            .unwrap();
        assert!(e.to_string().contains("needs a terminal"), "{e}");
    }
}
