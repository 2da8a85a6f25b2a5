//! Input and output files, the same way in every crate (issue 15, classes 3 and 5).
//!
//! **Inputs.** [`open_input`] and [`check_input`] accept only regular files (after following
//! symlinks): a directory, FIFO, socket or device gets one clear error ("is a directory, not a
//! regular file") instead of blocking on `open(2)` (a FIFO), failing later with an odd OS error,
//! or spinning on a read error.
//!
//! **Outputs.** [`AtomicFile`] writes to a temporary file beside the target
//! (`.NAME.PID.aitmp`) and renames it into place on [`AtomicFile::commit`], so a reader never
//! sees half a file. It
//! - refuses to replace anything but a regular file: a directory, FIFO, device node, socket, or
//!   a **symbolic link** (the link is neither followed nor replaced; name the link's target to
//!   write there) is an error, checked when the file is created and again before the rename;
//! - gives the written file the usual mode: `0666` less the umask for a new file (0644 under the
//!   common umask 022), the replaced file's permission bits when one is replaced;
//! - removes the temporary file when dropped uncommitted, on SIGINT and SIGTERM (a handler is
//!   installed the first time a temporary file is created, only where the signal still has its
//!   default action; it unlinks the live temporaries and re-raises the signal), and, when a
//!   directory is first written to, removes the temporaries that killed runs (SIGKILL, power
//!   loss) left there: `.*.PID.aitmp` files whose process no longer exists.

#![warn(missing_docs)]

use std::ffi::OsString;
use std::fs::{File, Metadata, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

/// Suffix of every temporary file.
pub const TMP_SUFFIX: &str = ".aitmp";

/// What kind of non-regular file `m` describes, for error messages.
fn kind(m: &Metadata) -> &'static str {
    let t = m.file_type();
    if t.is_dir() {
        return "a directory";
    }
    if t.is_symlink() {
        return "a symbolic link";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return "a FIFO";
        }
        if t.is_socket() {
            return "a socket";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_char_device() {
            return "a character device";
        }
    }
    "not a regular file"
}

fn not_regular(m: &Metadata, what: &str) -> io::Error {
    io::Error::new(
        io::ErrorKind::InvalidInput,
        format!("is {}, not a regular file{what}", kind(m)),
    )
}

/// The metadata of `path` if it is (or links to) a regular file; otherwise an error saying what
/// it is. Never opens the file, so it never blocks.
pub fn check_input(path: &Path) -> io::Result<Metadata> {
    let m = std::fs::metadata(path)?;
    if m.is_file() {
        Ok(m)
    } else {
        Err(not_regular(&m, ""))
    }
}

/// Open `path` for reading if it is a regular file (see [`check_input`]).
pub fn open_input(path: &Path) -> io::Result<File> {
    check_input(path)?;
    let f = File::open(path)?;
    // The path may have been swapped between the check and the open.
    let m = f.metadata()?;
    if !m.is_file() {
        return Err(not_regular(&m, ""));
    }
    Ok(f)
}

/// The whole of `path` if it is a regular file (see [`check_input`]); never blocks on a FIFO and
/// never reads a device. Allocates the file's length (plus nothing), read in one pass.
pub fn read_input(path: &Path) -> io::Result<Vec<u8>> {
    let mut f = open_input(path)?;
    let len = f.metadata()?.len();
    let mut bytes = Vec::with_capacity(usize::try_from(len).unwrap_or(0));
    io::Read::read_to_end(&mut f, &mut bytes)?;
    Ok(bytes)
}

/// [`read_input`] as UTF-8 text (an error naming the first invalid byte's offset otherwise).
pub fn read_input_to_string(path: &Path) -> io::Result<String> {
    String::from_utf8(read_input(path)?).map_err(|e| {
        io::Error::new(
            io::ErrorKind::InvalidData,
            format!(
                "is not UTF-8 text (invalid byte at offset {})",
                e.utf8_error().valid_up_to()
            ),
        )
    })
}

/// The longest parser message kept in an error, in characters ([`shorten`]).
pub const MAX_MESSAGE_CHARS: usize = 600;

/// A parser's message about an input, cut to [`MAX_MESSAGE_CHARS`] characters: parsers echo
/// what they refused (a JSON string, a TOML line), which in a hostile input can be megabytes.
pub fn shorten(message: &str) -> String {
    match message.char_indices().nth(MAX_MESSAGE_CHARS) {
        None => message.to_string(),
        Some((i, _)) => format!(
            "{}... ({} characters in all)",
            &message[..i],
            message.chars().count()
        ),
    }
}

/// Check that `path` may be replaced: absent, or a regular file (not followed if a symlink).
/// Returns the existing file's metadata.
pub fn check_output(path: &Path) -> io::Result<Option<Metadata>> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_file() => Ok(Some(m)),
        Ok(m) => Err(not_regular(
            &m,
            "; refusing to replace it (only a regular file is replaced)",
        )),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e),
    }
}

/// A file being written to a temporary name beside its target; see the crate docs.
#[derive(Debug)]
pub struct AtomicFile {
    file: Option<File>,
    tmp: PathBuf,
    path: PathBuf,
    slot: Option<usize>,
}

static COUNTER: AtomicU64 = AtomicU64::new(0);
static CLEANED: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn dir_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// A fresh temporary name beside `path` (`.NAME.PID.N.aitmp`), after the leftovers of killed
/// runs in its directory were removed (once per directory and process).
fn temporary_beside(path: &Path) -> io::Result<PathBuf> {
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "the path has no file name"))?;
    let dir = dir_of(path);
    clean_leftovers_once(dir);
    let mut tmp_name = OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(
        ".{}.{}{TMP_SUFFIX}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    Ok(dir.join(tmp_name))
}

impl AtomicFile {
    /// Start writing the file that will appear at `path`. Fails if `path` exists and is not a
    /// regular file, or the temporary file cannot be created (the error names it).
    pub fn create(path: &Path) -> io::Result<Self> {
        check_output(path)?;
        let tmp = temporary_beside(path)?;
        let mut opts = OpenOptions::new();
        opts.read(true).write(true).create_new(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::OpenOptionsExt;
            opts.mode(0o666);
        }
        let slot = signals::register(&tmp);
        let file = match opts.open(&tmp) {
            Ok(f) => f,
            Err(e) => {
                signals::unregister(slot);
                return Err(io::Error::new(
                    e.kind(),
                    format!("creating the temporary file {}: {e}", tmp.display()),
                ));
            }
        };
        Ok(AtomicFile {
            file: Some(file),
            tmp,
            path: path.to_path_buf(),
            slot,
        })
    }

    /// The open temporary file.
    pub fn file(&self) -> &File {
        self.file.as_ref().expect("file present until commit")
    }

    /// The open temporary file, mutably.
    pub fn file_mut(&mut self) -> &mut File {
        self.file.as_mut().expect("file present until commit")
    }

    /// The temporary file's path.
    pub fn tmp_path(&self) -> &Path {
        &self.tmp
    }

    /// The target path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Like [`AtomicFile::commit`], but the file only appears if nothing is at the path: an
    /// existing file (of any kind) is an `AlreadyExists` error and stays as it was; the
    /// temporary file is removed. (A hard link, then the temporary name unlinked: no window in
    /// which a reader sees half a file, and no race with another writer of the same name.)
    pub fn commit_new(mut self) -> io::Result<()> {
        let file = self.file.take().expect("file present until commit");
        file.sync_all()?;
        drop(file);
        std::fs::hard_link(&self.tmp, &self.path)?;
        std::fs::remove_file(&self.tmp)?;
        signals::unregister(self.slot.take());
        if let Ok(d) = File::open(dir_of(&self.path)) {
            let _ = d.sync_all();
        }
        Ok(())
    }

    /// Sync the data, give the file its mode, and rename it over the target (checked again to
    /// be absent or a regular file).
    pub fn commit(mut self) -> io::Result<()> {
        let file = self.file.take().expect("file present until commit");
        file.sync_all()?;
        drop(file);
        let old = check_output(&self.path)?;
        if let Some(old) = old {
            std::fs::set_permissions(&self.tmp, old.permissions())?;
        }
        std::fs::rename(&self.tmp, &self.path)?;
        signals::unregister(self.slot.take());
        // Make the rename durable; a directory that cannot be synced is not an error.
        if let Ok(d) = File::open(dir_of(&self.path)) {
            let _ = d.sync_all();
        }
        Ok(())
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.file_mut().write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.file_mut().flush()
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
        signals::unregister(self.slot.take());
    }
}

/// A directory being written under a temporary name beside its target (`.NAME.PID.N.aitmp`),
/// renamed into place by [`StagedDir::commit_new`] only if nothing is at the target. Removed
/// with its contents when dropped uncommitted; a killed run's staged directory is removed by
/// the next [`StagedDir`] or [`AtomicFile`] created in the same directory (a signal handler
/// cannot remove a tree safely, so on SIGINT/SIGTERM it stays until then).
#[derive(Debug)]
pub struct StagedDir {
    tmp: PathBuf,
    path: PathBuf,
    done: bool,
}

impl StagedDir {
    /// Creates the staged directory for `path`; an existing `path` (of any kind) is an
    /// `AlreadyExists` error.
    pub fn create(path: &Path) -> io::Result<Self> {
        if std::fs::symlink_metadata(path).is_ok() {
            return Err(io::Error::new(
                io::ErrorKind::AlreadyExists,
                "exists; refusing to write over it",
            ));
        }
        let tmp = temporary_beside(path)?;
        std::fs::create_dir(&tmp)?;
        Ok(StagedDir {
            tmp,
            path: path.to_path_buf(),
            done: false,
        })
    }

    /// The staged directory, to write into.
    pub fn staged(&self) -> &Path {
        &self.tmp
    }

    /// Renames the staged directory to the target if nothing is there yet (otherwise an
    /// `AlreadyExists` error, and the staged directory is removed).
    pub fn commit_new(mut self) -> io::Result<()> {
        if std::fs::symlink_metadata(&self.path).is_ok() {
            return Err(io::Error::new(
                io::ErrorKind::AlreadyExists,
                "appeared while writing; refusing to write over it",
            ));
        }
        std::fs::rename(&self.tmp, &self.path)?;
        self.done = true;
        if let Ok(d) = File::open(dir_of(&self.path)) {
            let _ = d.sync_all();
        }
        Ok(())
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

/// Write `bytes` to `path` whole or not at all (an [`AtomicFile`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let mut f = AtomicFile::create(path)?;
    f.write_all(bytes)?;
    f.commit()
}

/// The process id in a temporary file name `.NAME.PID.N.aitmp`, if it is one.
fn leftover_pid(name: &str) -> Option<u32> {
    let stem = name.strip_prefix('.')?.strip_suffix(TMP_SUFFIX)?;
    let mut parts = stem.rsplitn(3, '.');
    let n = parts.next()?;
    let pid = parts.next()?;
    parts.next().filter(|s| !s.is_empty())?;
    if n.is_empty() || !n.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    pid.parse().ok()
}

#[cfg(unix)]
fn process_gone(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    // SAFETY: kill with signal 0 only checks whether the process exists.
    let r = unsafe { libc::kill(pid, 0) };
    r != 0 && io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH)
}

#[cfg(not(unix))]
fn process_gone(_pid: u32) -> bool {
    false
}

/// Remove the temporaries of dead processes in `dir`; returns how many were removed.
pub fn clean_leftovers(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let own = std::process::id();
    let mut removed = 0;
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(pid) = name.to_str().and_then(leftover_pid) else {
            continue;
        };
        if pid == own || !process_gone(pid) {
            continue;
        }
        let gone = match e.file_type() {
            Ok(t) if t.is_file() => std::fs::remove_file(e.path()).is_ok(),
            // A staged directory ([`StagedDir`]) of a killed run.
            Ok(t) if t.is_dir() => std::fs::remove_dir_all(e.path()).is_ok(),
            _ => false,
        };
        removed += usize::from(gone);
    }
    removed
}

fn clean_leftovers_once(dir: &Path) {
    let key = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
    {
        let mut done = CLEANED.lock().unwrap_or_else(|e| e.into_inner());
        if done.contains(&key) {
            return;
        }
        done.push(key);
    }
    clean_leftovers(dir);
}

#[cfg(unix)]
mod signals {
    //! Live temporaries in fixed slots of C strings that an async-signal-safe handler unlinks.
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    use std::path::Path;
    use std::sync::atomic::{AtomicBool, AtomicPtr, Ordering};
    use std::sync::Once;

    const SLOTS: usize = 256;
    static LIVE: [AtomicPtr<libc::c_char>; SLOTS] =
        [const { AtomicPtr::new(std::ptr::null_mut()) }; SLOTS];
    static INSTALL: Once = Once::new();
    static INSTALLED: AtomicBool = AtomicBool::new(false);

    extern "C" fn on_signal(sig: libc::c_int) {
        for slot in &LIVE {
            let p = slot.swap(std::ptr::null_mut(), Ordering::SeqCst);
            if !p.is_null() {
                // SAFETY: p is a leaked, NUL-terminated CString; unlink is async-signal-safe.
                unsafe { libc::unlink(p) };
            }
        }
        // SAFETY: restoring the default action and re-raising are async-signal-safe.
        unsafe {
            libc::signal(sig, libc::SIG_DFL);
            libc::raise(sig);
        }
    }

    fn install() {
        for sig in [libc::SIGINT, libc::SIGTERM] {
            // SAFETY: sigaction with a zeroed struct queries, then sets, the disposition; the
            // handler only touches atomics and calls async-signal-safe functions.
            unsafe {
                let mut old: libc::sigaction = std::mem::zeroed();
                if libc::sigaction(sig, std::ptr::null(), &mut old) != 0
                    || old.sa_sigaction != libc::SIG_DFL
                {
                    continue;
                }
                let mut new: libc::sigaction = std::mem::zeroed();
                new.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as usize;
                libc::sigemptyset(&mut new.sa_mask);
                new.sa_flags = libc::SA_RESTART;
                if libc::sigaction(sig, &new, std::ptr::null_mut()) == 0 {
                    INSTALLED.store(true, Ordering::SeqCst);
                }
            }
        }
    }

    /// Put `tmp` in a free slot (none when all are taken: the leftover scan still removes it).
    pub fn register(tmp: &Path) -> Option<usize> {
        INSTALL.call_once(install);
        let c = CString::new(tmp.as_os_str().as_bytes()).ok()?;
        let p = c.into_raw();
        for (i, slot) in LIVE.iter().enumerate() {
            if slot
                .compare_exchange(std::ptr::null_mut(), p, Ordering::SeqCst, Ordering::SeqCst)
                .is_ok()
            {
                return Some(i);
            }
        }
        // SAFETY: p came from CString::into_raw above and was never shared.
        drop(unsafe { CString::from_raw(p) });
        None
    }

    /// Empty the slot. Its string is leaked on purpose: a signal handler running on another
    /// thread may still be reading it (a few dozen bytes per written file).
    pub fn unregister(slot: Option<usize>) {
        if let Some(i) = slot {
            LIVE[i].store(std::ptr::null_mut(), Ordering::SeqCst);
        }
    }
}

#[cfg(not(unix))]
mod signals {
    use std::path::Path;
    pub fn register(_tmp: &Path) -> Option<usize> {
        None
    }
    pub fn unregister(_slot: Option<usize>) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "fileio-test-{tag}-{}-{}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn entries(d: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn inputs_that_are_not_regular_files_are_refused_without_blocking() {
        let d = tmpdir("in");
        let e = open_input(&d).unwrap_err();
        assert_eq!(e.to_string(), "is a directory, not a regular file");
        assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
        #[cfg(unix)]
        {
            let fifo = d.join("fifo");
            let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
            assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
            // Opening a FIFO for reading would block until a writer appears.
            let e = open_input(&fifo).unwrap_err();
            assert_eq!(e.to_string(), "is a FIFO, not a regular file");
            let e = open_input(Path::new("/dev/null")).unwrap_err();
            assert_eq!(e.to_string(), "is a character device, not a regular file");
        }
        #[cfg(unix)]
        {
            let fifo = d.join("fifo");
            let e = read_input(&fifo).unwrap_err();
            assert_eq!(e.to_string(), "is a FIFO, not a regular file");
            let e = read_input_to_string(&d).unwrap_err();
            assert_eq!(e.to_string(), "is a directory, not a regular file");
        }
        let f = d.join("f");
        std::fs::write(&f, b"x").unwrap();
        assert!(open_input(&f).is_ok());
        assert_eq!(read_input(&f).unwrap(), b"x");
        assert_eq!(read_input_to_string(&f).unwrap(), "x");
        std::fs::write(&f, b"ab\xffc").unwrap();
        let e = read_input_to_string(&f).unwrap_err();
        assert_eq!(
            e.to_string(),
            "is not UTF-8 text (invalid byte at offset 2)"
        );
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn only_regular_files_are_replaced() {
        let d = tmpdir("out");
        let sub = d.join("sub");
        std::fs::create_dir(&sub).unwrap();
        let e = write_atomic(&sub, b"x").unwrap_err().to_string();
        assert_eq!(
            e,
            "is a directory, not a regular file; refusing to replace it (only a regular file is replaced)"
        );
        #[cfg(unix)]
        {
            let target = d.join("target");
            std::fs::write(&target, b"old").unwrap();
            let link = d.join("link");
            std::os::unix::fs::symlink(&target, &link).unwrap();
            let e = write_atomic(&link, b"new").unwrap_err().to_string();
            assert!(
                e.starts_with("is a symbolic link, not a regular file"),
                "{e}"
            );
            assert_eq!(std::fs::read(&target).unwrap(), b"old");
            assert!(std::fs::symlink_metadata(&link)
                .unwrap()
                .file_type()
                .is_symlink());
            let e = write_atomic(Path::new("/dev/null"), b"x")
                .unwrap_err()
                .to_string();
            assert!(e.starts_with("is a character device"), "{e}");
        }
        // No temporary is left behind by any refusal.
        assert_eq!(entries(&d), ["link", "sub", "target"]);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[cfg(unix)]
    #[test]
    fn modes_follow_the_umask_or_the_replaced_file() {
        use std::os::unix::fs::PermissionsExt;
        let d = tmpdir("mode");
        let f = d.join("new.bin");
        write_atomic(&f, b"abc").unwrap();
        // The umask of this process, read back from a file created with 0666.
        let probe = d.join("probe");
        OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode_for_test(0o666)
            .open(&probe)
            .unwrap();
        let expect = std::fs::metadata(&probe).unwrap().permissions().mode() & 0o777;
        let mode = std::fs::metadata(&f).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, expect);
        assert_ne!(mode, 0o600, "not tempfile's 0600");
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o640)).unwrap();
        write_atomic(&f, b"def").unwrap();
        assert_eq!(std::fs::read(&f).unwrap(), b"def");
        assert_eq!(
            std::fs::metadata(&f).unwrap().permissions().mode() & 0o777,
            0o640
        );
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[cfg(unix)]
    trait ModeForTest {
        fn mode_for_test(&mut self, m: u32) -> &mut Self;
    }
    #[cfg(unix)]
    impl ModeForTest for OpenOptions {
        fn mode_for_test(&mut self, m: u32) -> &mut Self {
            use std::os::unix::fs::OpenOptionsExt;
            self.mode(m)
        }
    }

    #[test]
    fn dropped_writers_leave_nothing_and_leftovers_of_dead_processes_are_removed() {
        let d = tmpdir("left");
        {
            let mut f = AtomicFile::create(&d.join("a.bin")).unwrap();
            f.write_all(b"partial").unwrap();
            assert_eq!(entries(&d).len(), 1);
        }
        assert!(entries(&d).is_empty());
        // A pid far above pid_max (4194304) belongs to no process; our own pid is alive.
        std::fs::write(d.join(".a.bin.999999999.0.aitmp"), b"x").unwrap();
        let own = format!(".a.bin.{}.7.aitmp", std::process::id());
        std::fs::write(d.join(&own), b"x").unwrap();
        std::fs::write(d.join("keep.aitmp"), b"x").unwrap();
        assert_eq!(clean_leftovers(&d), 1);
        assert_eq!(entries(&d), [own.as_str(), "keep.aitmp"]);
        assert_eq!(leftover_pid(".m.aim.123.4.aitmp"), Some(123));
        assert_eq!(leftover_pid(".x.y.z.55.0.aitmp"), Some(55));
        assert_eq!(leftover_pid("m.aim.123.4.aitmp"), None);
        assert_eq!(leftover_pid("..123.4.aitmp"), None);
        std::fs::remove_dir_all(&d).unwrap();
    }

    /// A child process (this test binary, re-run on the helper below) holds a temporary file
    /// and is sent SIGTERM / SIGINT: the temporary is gone when it has died of the signal.
    #[cfg(unix)]
    #[test]
    fn long_messages_are_cut() {
        assert_eq!(shorten("short"), "short");
        let long = "é".repeat(MAX_MESSAGE_CHARS + 5);
        let cut = shorten(&long);
        assert!(cut.starts_with(&"é".repeat(MAX_MESSAGE_CHARS)));
        assert!(cut.ends_with(&format!(
            "... ({} characters in all)",
            MAX_MESSAGE_CHARS + 5
        )));
    }

    #[test]
    fn staged_directories_appear_whole_or_not_at_all() {
        let d = tmpdir("staged");
        let out = d.join("dataset");
        let s = StagedDir::create(&out).unwrap();
        std::fs::write(s.staged().join("a"), b"1").unwrap();
        assert!(!out.exists());
        s.commit_new().unwrap();
        assert_eq!(std::fs::read(out.join("a")).unwrap(), b"1");
        // An existing target is refused; a dropped staging directory leaves nothing.
        assert_eq!(
            StagedDir::create(&out).unwrap_err().kind(),
            io::ErrorKind::AlreadyExists
        );
        let other = d.join("other");
        let s = StagedDir::create(&other).unwrap();
        std::fs::write(s.staged().join("b"), b"2").unwrap();
        drop(s);
        assert_eq!(entries(&d), ["dataset"]);
        // A killed run's staged directory (a PID that no longer exists) is removed by the next
        // staging in the same directory.
        let dead = d.join(".x.999999999.0.aitmp");
        std::fs::create_dir(&dead).unwrap();
        std::fs::write(dead.join("f"), b"3").unwrap();
        assert_eq!(clean_leftovers(&d), 1);
        assert_eq!(entries(&d), ["dataset"]);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn signals_remove_live_temporaries() {
        if let Ok(dir) = std::env::var("FILEIO_SIGNAL_CHILD_DIR") {
            let f = AtomicFile::create(&Path::new(&dir).join("out.bin")).unwrap();
            println!("READY {}", f.tmp_path().display());
            std::thread::sleep(std::time::Duration::from_secs(30));
            drop(f);
            return;
        }
        use std::io::{BufRead, BufReader};
        use std::os::unix::process::ExitStatusExt;
        for sig in [libc::SIGTERM, libc::SIGINT] {
            let d = tmpdir("sig");
            let mut cmd = std::process::Command::new(std::env::current_exe().unwrap());
            // A child inherits ignored signals (a test run started in the background by a
            // non-interactive shell ignores SIGINT), and the handler is only installed where
            // the default action is in force: give the child the defaults.
            {
                use std::os::unix::process::CommandExt;
                unsafe {
                    cmd.pre_exec(|| {
                        libc::signal(libc::SIGINT, libc::SIG_DFL);
                        libc::signal(libc::SIGTERM, libc::SIG_DFL);
                        Ok(())
                    });
                }
            }
            let mut child = cmd
                .args([
                    "--exact",
                    "tests::signals_remove_live_temporaries",
                    "--nocapture",
                    "--test-threads=1",
                ])
                .env("FILEIO_SIGNAL_CHILD_DIR", &d)
                .stdout(std::process::Stdio::piped())
                .spawn()
                .unwrap();
            let mut out = BufReader::new(child.stdout.take().unwrap());
            let mut line = String::new();
            loop {
                line.clear();
                assert!(out.read_line(&mut line).unwrap() > 0, "child ended early");
                // libtest may print "test NAME ... " on the same line first.
                if let Some(i) = line.find("READY ") {
                    line.drain(..i + "READY ".len());
                    break;
                }
            }
            let tmp = PathBuf::from(line.trim_end());
            assert!(tmp.exists());
            unsafe { libc::kill(child.id() as libc::pid_t, sig) };
            let status = child.wait().unwrap();
            assert_eq!(status.signal(), Some(sig), "died of the signal");
            assert!(!tmp.exists(), "temporary removed on signal {sig}");
            assert!(entries(&d).is_empty());
            std::fs::remove_dir_all(&d).unwrap();
        }
    }
}
