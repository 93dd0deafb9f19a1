//! Helpers for the end-to-end tests: the real `a2r-server` binary on an ephemeral port,
//! model directories, test videos.
#![allow(dead_code)]

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use a2r_client::{RewardClient, Video};

/// Directory of the workspace's binaries (`$A2R_BIN_DIR`, else beside this test's deps dir).
pub fn bin_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("A2R_BIN_DIR") {
        return PathBuf::from(d);
    }
    let exe = std::env::current_exe().expect("current exe");
    exe.parent()
        .and_then(Path::parent)
        .expect("target dir")
        .to_path_buf()
}

pub fn bin(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(
        p.is_file(),
        "{} not built: run `cargo test --release --workspace` (it builds every binary)",
        p.display()
    );
    p
}

/// A tiny random-weight model directory (mechanics only).
pub fn tiny_model(dir: &Path, seed: u64) -> PathBuf {
    let out = dir.join(format!("tiny-{seed}"));
    let seed = seed.to_string();
    run_a2r([
        OsStr::new("init-model"),
        "--tiny".as_ref(),
        "--force".as_ref(),
        "--seed".as_ref(),
        seed.as_ref(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    out
}

/// Runs `a2r ARGS` and returns its stdout, failing the test with its stderr if it fails.
pub fn run_a2r<S: AsRef<OsStr>>(args: impl IntoIterator<Item = S>) -> String {
    run_bin("a2r", args)
}

/// Runs the workspace binary `name` with ARGS and returns its stdout, failing the test with
/// its stderr if it fails.
pub fn run_bin<S: AsRef<OsStr>>(name: &str, args: impl IntoIterator<Item = S>) -> String {
    let args: Vec<S> = args.into_iter().collect();
    let out = Command::new(bin(name))
        .args(&args)
        .output()
        .unwrap_or_else(|e| panic!("run {name}: {e}"));
    assert!(
        out.status.success(),
        "{name} {:?} failed:\n{}",
        args.iter().map(AsRef::as_ref).collect::<Vec<&OsStr>>(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The committed trained model (`models/adapt2reward-metaworld`: manifest + adapter; its
/// backbones come from the backbone directory, checked by hash).
pub fn committed_model_dir() -> PathBuf {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/adapt2reward-metaworld");
    assert!(
        d.join("model.json").is_file(),
        "no model at {}",
        d.display()
    );
    d
}

/// A running server process.
pub struct ServerProc {
    pub child: Child,
    pub addr: String,
    pub log: PathBuf,
    _dir: tempfile::TempDir,
}

impl ServerProc {
    /// Starts `a2r-server` on 127.0.0.1:0 and waits until it has bound its port.
    pub fn start(model_dir: &Path, args: &[&str]) -> ServerProc {
        Self::spawn_with_env(model_dir, "127.0.0.1:0", args, &[], true)
    }

    /// Starts it on `addr` (a fixed port, e.g. to restart a server where it was).
    pub fn start_at(model_dir: &Path, addr: &str, args: &[&str]) -> ServerProc {
        Self::spawn_with_env(model_dir, addr, args, &[], true)
    }

    /// As `start`, with extra environment variables.
    pub fn start_with_env(model_dir: &Path, args: &[&str], env: &[(&str, &str)]) -> ServerProc {
        Self::spawn_with_env(model_dir, "127.0.0.1:0", args, env, true)
    }

    /// Starts it without waiting for the port (for start-up failures).
    pub fn spawn(model_dir: &Path, args: &[&str], wait_bound: bool) -> ServerProc {
        Self::spawn_with_env(model_dir, "127.0.0.1:0", args, &[], wait_bound)
    }

    fn spawn_with_env(
        model_dir: &Path,
        addr: &str,
        args: &[&str],
        env: &[(&str, &str)],
        wait_bound: bool,
    ) -> ServerProc {
        let dir = tempfile::tempdir().expect("tempdir");
        let addr_file = dir.path().join("addr");
        let log = dir.path().join("server.log");
        let child = Command::new(bin("a2r-server"))
            .args(["--addr", addr, "--log-format", "text"])
            // Metrics on a port of their own per server: tests run servers side by side.
            .args(["--metrics-addr", "127.0.0.1:0"])
            .arg("--bound-addr-file")
            .arg(&addr_file)
            .arg("--model-dir")
            .arg(model_dir)
            .args(args)
            .env("RUST_LOG", "info,a2r_server=debug")
            .envs(env.iter().copied())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).expect("log file"))
            .spawn()
            .expect("spawn a2r-server");
        let mut s = ServerProc {
            child,
            addr: String::new(),
            log,
            _dir: dir,
        };
        if wait_bound {
            let start = Instant::now();
            while !addr_file.is_file() {
                if let Ok(Some(st)) = s.child.try_wait() {
                    panic!("server exited early ({st}):\n{}", s.log_text());
                }
                assert!(
                    start.elapsed() < Duration::from_secs(60),
                    "server did not bind"
                );
                std::thread::sleep(Duration::from_millis(10));
            }
            s.addr = std::fs::read_to_string(&addr_file).expect("addr file");
        }
        s
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    pub fn sigterm(&self) {
        let st = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .expect("kill");
        assert!(st.success());
    }

    /// Waits for the process to exit.
    pub fn wait_exit(&mut self, timeout: Duration) -> ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().expect("try_wait") {
                return st;
            }
            assert!(
                start.elapsed() < timeout,
                "server still running after {timeout:?}:\n{}",
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits until the log contains `needle`.
    pub fn wait_log(&self, needle: &str, timeout: Duration) -> bool {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if self.log_text().contains(needle) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        false
    }
}

impl Drop for ServerProc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A 60-frame 180×120 RGB video of a square moving left to right, packed.
pub fn moving_square(frames: usize, seed: u8) -> Video {
    let (h, w) = (120usize, 180usize);
    let mut data = vec![0u8; frames * h * w * 3];
    for t in 0..frames {
        let x0 = 10 + t * (w - 50) / frames.max(1);
        for y in 40..80 {
            for x in x0..x0 + 30 {
                let i = ((t * h + y) * w + x) * 3;
                data[i] = 200u8.wrapping_add(seed);
                data[i + 1] = 40;
                data[i + 2] = 40u8.wrapping_add(seed.wrapping_mul(3));
            }
        }
        for y in 0..h {
            for x in 0..w {
                let i = ((t * h + y) * w + x) * 3;
                if data[i] == 0 {
                    data[i] = (x / 2) as u8;
                    data[i + 1] = (y * 2) as u8;
                    data[i + 2] = 90;
                }
            }
        }
    }
    Video::Packed {
        frames,
        height: h,
        width: w,
        data,
    }
}

/// (frames, height, width, RGB8 bytes) of a packed video.
pub fn packed_parts(v: &Video) -> (usize, usize, usize, &[u8]) {
    let Video::Packed {
        frames,
        height,
        width,
        data,
    } = v
    else {
        panic!("packed video expected")
    };
    (*frames, *height, *width, data)
}

/// A PNG encoding of frame `t` of a packed video.
pub fn png_frame(v: &Video, t: usize) -> Vec<u8> {
    let (_, height, width, data) = packed_parts(v);
    let size = height * width * 3;
    let img = image::RgbImage::from_raw(
        width as u32,
        height as u32,
        data[t * size..(t + 1) * size].to_vec(),
    )
    .expect("image");
    let mut buf = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Png)
        .expect("png");
    buf
}

/// Resident memory of process `pid` in KiB (VmRSS; 0 where /proc has no such process).
pub fn rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1).map(str::to_string))
        })
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// A single-threaded runtime for a test's client side.
pub fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime")
}

/// A two-thread runtime, for tests whose client tasks must run beside a blocked one.
pub fn rt_multi() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime")
}

/// A client of `addr` once the server reports SERVING (60 s at most).
pub async fn serving_client(addr: &str) -> RewardClient {
    let c = RewardClient::connect_lazy(addr).expect("client");
    c.wait_for_health(Duration::from_secs(60))
        .await
        .expect("SERVING");
    c
}

/// Whether a call ended because its deadline passed: tonic's client reports its own timer as
/// CANCELLED ("Timeout expired"), the server's as DEADLINE_EXCEEDED, whichever fires first.
pub fn deadline_passed(code: tonic::Code) -> bool {
    matches!(code, tonic::Code::DeadlineExceeded | tonic::Code::Cancelled)
}

/// Deterministic pseudo-random values in [-1, 1] (xorshift32 from `seed`): stand-in frames.
pub fn pseudo_random_values(len: usize, seed: u32) -> Vec<f32> {
    let mut x = seed.wrapping_mul(2654435761).wrapping_add(1);
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x % 2001) as f32 / 1000.0 - 1.0
        })
        .collect()
}
