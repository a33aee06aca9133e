//! The `farsight` binary: a thin CLI over the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

use farsight::config::Config;
use farsight::eval::{self, Counts, MatchConfig, BIN_NAMES};
use farsight::frame::{Calibration, Frame, FrameInput};
use farsight::image_io;
use farsight::kitti::{KittiCalib, KittiDir};
use farsight::output::{self, FrameJson};
use farsight::pipeline::{Mode, Pipeline};

#[derive(Parser)]
#[command(name = "farsight", version, about = "Stereo-guided selective super-resolution perception")]
struct Cli {
    /// Configuration file layered over the embedded default.
    #[arg(long, global = true, env = "FARSIGHT_CONFIG")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Detect objects in one frame and print them with distances.
    Detect(DetectArgs),
    /// Run modes over a KITTI folder and count true detections by distance against label_2.
    Eval(EvalArgs),
    /// Per-stage timings of each mode on the same frames, and the tracked ratios.
    Bench(BenchArgs),
    /// Run the sidecar: gRPC + HTTP (health, readiness, metrics, detect).
    Serve(ServeArgs),
    /// Call a running sidecar's Detect over gRPC and print the same JSON as `detect`.
    Client(ClientArgs),
    /// Bounded load on a sidecar (or one it starts): N concurrent DetectStream/Detect loops for S
    /// seconds; prints answers per status code, latency p50/p99 and the server's peak RSS.
    Load(LoadArgs),
    /// Diagnostics: hammer the learner database with synthetic frames, one transaction per frame,
    /// printing `committed <camera> <frames_seen> <threshold>` after each commit (crash tests).
    #[command(hide = true)]
    SoakLearner(SoakArgs),
}

#[derive(Args)]
struct SoakArgs {
    #[arg(long)]
    db: PathBuf,
    /// Frames to write (0 = until killed).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    #[arg(long, default_value = "soak")]
    camera_id: String,
}

#[derive(Args)]
struct ServeArgs {
    /// gRPC listen address (default: server.grpc_addr).
    #[arg(long)]
    grpc_addr: Option<String>,
    /// HTTP listen address (default: server.http_addr).
    #[arg(long)]
    http_addr: Option<String>,
    /// Learner SQLite database (default: learner.db, else ~/.local/state/farsight/learner.db).
    #[arg(long)]
    db: Option<PathBuf>,
    /// Move an unusable learner database aside and start anew.
    #[arg(long)]
    reset_learner: bool,
}

#[derive(Args)]
struct ClientArgs {
    /// The sidecar's gRPC address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    #[command(flatten)]
    input: InputArgs,
    /// Mode override ("" = the server's default).
    #[arg(long, default_value = "")]
    mode: String,
    #[arg(long, default_value = "cli")]
    camera_id: String,
    /// gRPC deadline, milliseconds (0 = none).
    #[arg(long, default_value_t = 0)]
    timeout_ms: u64,
}

#[derive(Args)]
struct LoadArgs {
    /// The sidecar's gRPC address (not with --spawn).
    #[arg(long, default_value = "http://127.0.0.1:50051", conflicts_with = "spawn")]
    server: String,
    /// Start `farsight serve` on ephemeral loopback ports as a child, load it, then stop it with SIGTERM.
    #[arg(long)]
    spawn: bool,
    /// Learner database of the spawned server (default: a fresh file in the temporary directory).
    #[arg(long, requires = "spawn")]
    db: Option<PathBuf>,
    /// Process id of the server, for its memory (/proc/PID/status); the child with --spawn.
    #[arg(long, conflicts_with = "spawn")]
    pid: Option<u32>,
    /// Concurrent loops, each on its own connection with one frame in flight.
    #[arg(long, default_value_t = 8)]
    streams: usize,
    /// How long to send, seconds.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// stream (DetectStream: waits for a worker slot), unary (Detect: refused when the queue is full), mixed (half each).
    #[arg(long, default_value = "mixed")]
    rpc: String,
    /// Without --kitti/--left: a synthetic random-texture stereo pair of this size (--kitti DIR without --frame sends every frame of DIR in turn).
    #[arg(long, default_value = "640x192")]
    synthetic: String,
    #[command(flatten)]
    input: InputArgs,
    /// Mode ("" = the server's default).
    #[arg(long, default_value = "")]
    mode: String,
    /// Camera id prefix (each loop appends its index).
    #[arg(long, default_value = "load")]
    camera_id: String,
    /// A frame unanswered for this long counts as HUNG, milliseconds.
    #[arg(long, default_value_t = 60_000)]
    frame_timeout_ms: u64,
    /// Pause after a RESOURCE_EXHAUSTED answer, milliseconds.
    #[arg(long, default_value_t = 20)]
    backoff_ms: u64,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Json,
    Table,
}

#[derive(Args)]
struct InputArgs {
    /// Left image (PNG/JPEG).
    #[arg(long, conflicts_with = "kitti")]
    left: Option<PathBuf>,
    /// Right image (PNG/JPEG): stereo input.
    #[arg(long, conflicts_with_all = ["depth", "kitti"])]
    right: Option<PathBuf>,
    /// Depth map (uint16 PNG, metres = value/256): RGB-D input.
    #[arg(long, conflicts_with = "kitti")]
    depth: Option<PathBuf>,
    /// Calibration: a KITTI calib file (P2/P3).
    #[arg(long, conflicts_with = "kitti")]
    calib: Option<PathBuf>,
    /// A KITTI object folder (image_2, image_3, calib, velodyne).
    #[arg(long)]
    kitti: Option<PathBuf>,
    /// Frame id in the KITTI folder.
    #[arg(long, requires = "kitti")]
    frame: Option<String>,
}

#[derive(Args)]
struct DetectArgs {
    #[command(flatten)]
    input: InputArgs,
    /// baseline, near, sahi, full-sr, static, dynamic or adaptive (default: pipeline.mode).
    #[arg(long)]
    mode: Option<String>,
    #[arg(long, value_enum, default_value = "json")]
    format: Format,
    /// Write the left image with boxes, tiles and distances.
    #[arg(long)]
    draw: Option<PathBuf>,
}

#[derive(Args)]
struct EvalArgs {
    /// A KITTI object folder with label_2.
    #[arg(long)]
    kitti: PathBuf,
    /// Comma-separated modes.
    #[arg(long, default_value = "baseline,sahi,full-sr,static,dynamic", value_delimiter = ',')]
    modes: Vec<String>,
    /// Only these frame ids (default: all of image_2).
    #[arg(long, value_delimiter = ',')]
    frames: Vec<String>,
    /// IoU for a true detection.
    #[arg(long, default_value_t = 0.5)]
    iou: f32,
    /// Write the counts as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
struct BenchArgs {
    /// A KITTI object folder.
    #[arg(long)]
    kitti: PathBuf,
    /// Frame ids (default: 000107).
    #[arg(long, value_delimiter = ',', default_value = "000107")]
    frames: Vec<String>,
    /// Comma-separated modes.
    #[arg(long, default_value = "baseline,sahi,full-sr,static,dynamic", value_delimiter = ',')]
    modes: Vec<String>,
    /// Runs per frame and mode.
    #[arg(long, default_value_t = 3)]
    repeat: usize,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn init_tracing(cfg: &Config) {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&cfg.log.level));
    let b = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = if cfg.log.format == "json" {
        b.json().try_init()
    } else {
        b.try_init()
    };
}

fn parse_modes(v: &[String]) -> Result<Vec<Mode>> {
    v.iter().map(|m| m.parse::<Mode>().map_err(anyhow::Error::msg)).collect()
}

fn read_frame(a: &InputArgs, max_dim: u32) -> Result<Frame> {
    if let Some(dir) = &a.kitti {
        let id = a.frame.as_deref().context("--frame is required with --kitti")?;
        return Ok(KittiDir::new(dir).frame(id, max_dim)?);
    }
    let left_path = a
        .left
        .as_deref()
        .context("give --left with --right or --depth, or --kitti DIR --frame ID")?;
    let calib_path = a.calib.as_deref().context("--calib is required with --left")?;
    let calibration = read_calib(calib_path)?;
    let left = image_io::read_image("left", left_path, max_dim)?;
    let input = match (&a.right, &a.depth) {
        (Some(r), None) => FrameInput::Stereo {
            left,
            right: image_io::read_image("right", r, max_dim)?,
        },
        (None, Some(d)) => FrameInput::Rgbd {
            left,
            depth: image_io::read_depth_png("depth", d, max_dim)?,
        },
        _ => bail!("give exactly one of --right (stereo) or --depth (RGB-D)"),
    };
    let id = left_path.file_stem().and_then(|s| s.to_str()).unwrap_or("frame").to_string();
    Ok(Frame {
        frame_id: id,
        camera_id: "cli".into(),
        input,
        calibration,
    })
}

fn read_calib(path: &Path) -> Result<Calibration> {
    let text = std::fs::read_to_string(path).with_context(|| format!("calib: cannot read {}", path.display()))?;
    Ok(KittiCalib::parse(&path.display().to_string(), &text)?.calibration())
}

fn detect(cfg: &Config, a: &DetectArgs) -> Result<()> {
    let mode: Mode = a
        .mode
        .as_deref()
        .unwrap_or(&cfg.pipeline.mode)
        .parse()
        .map_err(anyhow::Error::msg)?;
    let frame = read_frame(&a.input, cfg.limits.max_dim as u32)?;
    frame.validate(cfg.limits.max_dim)?;
    let pipeline = Pipeline::new(cfg)?;
    let result = pipeline.run(&frame, mode)?;
    let json = FrameJson::from(&result);
    if let Some(p) = &a.draw {
        let img = farsight::draw::overlay(frame.left(), &json)?;
        farsight::draw::write(p, &img).map_err(anyhow::Error::msg)?;
    }
    match a.format {
        Format::Json => println!("{}", serde_json::to_string(&json)?),
        Format::Table => print!("{}", output::table(&json)),
    }
    Ok(())
}

fn eval_cmd(cfg: &Config, a: &EvalArgs) -> Result<()> {
    let modes = parse_modes(&a.modes)?;
    let dir = KittiDir::new(&a.kitti);
    let ids = if a.frames.is_empty() { dir.frame_ids()? } else { a.frames.clone() };
    let pipeline = Pipeline::new(cfg)?;
    let mcfg = MatchConfig {
        iou: a.iou,
        ..Default::default()
    };
    let mut rows = Vec::new();
    for mode in &modes {
        let mut total = Counts::default();
        let mut ms = 0.0;
        for id in &ids {
            let frame = dir.frame(id, cfg.limits.max_dim as u32)?;
            let labels = dir.labels(id)?;
            let r = pipeline.run(&frame, *mode)?;
            ms += r.timings.total;
            total.add(&eval::match_frame(&r.detections, &labels, &mcfg));
        }
        let per_frame = ms / ids.len().max(1) as f64;
        tracing::info!(mode = mode.as_str(), ms_per_frame = per_frame, "eval mode done");
        rows.push((mode.as_str().to_string(), total, per_frame));
    }
    println!(
        "{:<9} {}  {:>5} {:>8}",
        "mode",
        BIN_NAMES.map(|b| format!("{b:>9}")).join(" "),
        "FP",
        "ms/frame"
    );
    if let Some((_, c, _)) = rows.first() {
        println!("{:<9} {}", "(gt)", c.gt.map(|g| format!("{g:>9}")).join(" "));
    }
    for (m, c, t) in &rows {
        println!("{:<9} {}  {:>5} {:>8.0}", m, c.tp.map(|v| format!("{v:>9}")).join(" "), c.fp, t);
    }
    if let Some(p) = &a.json {
        let v: Vec<_> = rows
            .iter()
            .map(|(m, c, t)| serde_json::json!({"mode": m, "counts": c, "ms_per_frame": t}))
            .collect();
        std::fs::write(p, serde_json::to_string_pretty(&v)?).with_context(|| format!("--json: cannot write {}", p.display()))?;
    }
    Ok(())
}

fn bench_cmd(cfg: &Config, a: &BenchArgs) -> Result<()> {
    let modes = parse_modes(&a.modes)?;
    let dir = KittiDir::new(&a.kitti);
    let frames = a
        .frames
        .iter()
        .map(|id| dir.frame(id, cfg.limits.max_dim as u32))
        .collect::<Result<Vec<_>, _>>()?;
    let pipeline = Pipeline::new(cfg)?;
    let report = farsight::bench::run(&pipeline, &frames, &modes, a.repeat)?;
    print!("{}", farsight::bench::table(&report));
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?).with_context(|| format!("--json: cannot write {}", p.display()))?;
    }
    Ok(())
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("tokio runtime")
}

fn serve_cmd(mut cfg: Config, a: &ServeArgs) -> Result<()> {
    if let Some(g) = &a.grpc_addr {
        cfg.server.grpc_addr = g.clone();
    }
    if let Some(h) = &a.http_addr {
        cfg.server.http_addr = h.clone();
    }
    if let Some(db) = &a.db {
        cfg.learner.db = db.display().to_string();
    }
    let opts = farsight::server::RunOptions {
        reset_learner: a.reset_learner,
    };
    runtime()?.block_on(async move {
        let grpc = tokio::net::TcpListener::bind(&cfg.server.grpc_addr)
            .await
            .with_context(|| format!("server.grpc_addr: cannot bind {}", cfg.server.grpc_addr))?;
        let http = tokio::net::TcpListener::bind(&cfg.server.http_addr)
            .await
            .with_context(|| format!("server.http_addr: cannot bind {}", cfg.server.http_addr))?;
        farsight::server::run(cfg, grpc, http, opts, farsight::server::shutdown_signal(), |g, h| {
            use std::io::Write;
            println!("farsight serving grpc={g} http={h}");
            let _ = std::io::stdout().flush();
        })
        .await?;
        Ok(())
    })
}

fn client_cmd(cfg: &Config, a: &ClientArgs) -> Result<()> {
    use farsight::proto::v1 as pb;
    let max_dim = cfg.limits.max_dim as u32;
    let (frame_id, left, right, depth, calibration) = client_inputs(&a.input, max_dim)?;
    let req = pb::DetectRequest {
        camera_id: a.camera_id.clone(),
        frame_id,
        left: Some(pb::Image {
            data: Some(pb::image::Data::Encoded(left)),
        }),
        right: right.map(|r| pb::Image {
            data: Some(pb::image::Data::Encoded(r)),
        }),
        depth: depth.map(|d| pb::Depth {
            data: Some(pb::depth::Data::PngU16(d)),
        }),
        calibration: Some(pb::Calibration {
            fx: calibration.fx,
            fy: calibration.fy,
            cx: calibration.cx,
            cy: calibration.cy,
            baseline_m: calibration.baseline_m,
        }),
        options: Some(pb::DetectOptions {
            mode: a.mode.clone(),
            ..Default::default()
        }),
    };
    let server = a.server.clone();
    let timeout = a.timeout_ms;
    let resp = runtime()?.block_on(async move {
        let mut client = pb::perception_client::PerceptionClient::connect(server.clone())
            .await
            .with_context(|| format!("--server: cannot connect to {server}"))?
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20);
        let mut request = tonic::Request::new(req);
        if timeout > 0 {
            request.set_timeout(std::time::Duration::from_millis(timeout));
        }
        let r = client
            .detect(request)
            .await
            .map_err(|s| anyhow::anyhow!("{:?}: {}", s.code(), s.message()))?;
        anyhow::Ok(r.into_inner())
    })?;
    println!("{}", serde_json::to_string(&response_json(&resp))?);
    Ok(())
}

/// The `detect` JSON from a gRPC response.
fn response_json(r: &farsight::proto::v1::DetectResponse) -> serde_json::Value {
    let dets: Vec<serde_json::Value> = r
        .detections
        .iter()
        .map(|d| {
            let b = d.r#box.unwrap_or_default();
            serde_json::json!({
                "box": [b.x1, b.y1, b.x2, b.y2], "score": d.score, "class": d.class_name, "class_id": d.class_id,
                "distance_m": d.distance_m, "branch": if d.branch == 2 { "far" } else { "near" },
            })
        })
        .collect();
    let tiles: Vec<serde_json::Value> = r
        .tiles
        .iter()
        .map(|t| {
            let b = t.r#box.unwrap_or_default();
            serde_json::json!({"box": [b.x1 as i32, b.y1 as i32, b.x2 as i32, b.y2 as i32], "scale": t.scale})
        })
        .collect();
    let t = r.timings.unwrap_or_default();
    serde_json::json!({
        "frame": r.frame_id, "mode": r.mode, "detections": dets, "tiles": tiles, "decision": r.decision.as_ref().map(|d| serde_json::json!({"score": d.score, "curvature": d.curvature, "density": d.density, "visibility": d.visibility, "stability": d.stability, "threshold": d.threshold, "far_share": d.far_share, "sr_on": d.sr_on, "reason": d.reason, "phase": d.phase, "far_distance_m": d.far_distance_m})),
        "timings_ms": {"stereo": t.stereo_ms, "tiling": t.tiling_ms, "sr": t.sr_ms, "near": t.near_ms, "far": t.far_ms, "fusion": t.fusion_ms, "total": t.total_ms},
    })
}

type ClientInputs = (String, Vec<u8>, Option<Vec<u8>>, Option<Vec<u8>>, Calibration);

/// Encoded bytes for a request: files as they are; a KITTI frame without image_3 as RGB-D with
/// its Velodyne depth encoded as a uint16 PNG.
fn client_inputs(a: &InputArgs, max_dim: u32) -> Result<ClientInputs> {
    let read = |p: &Path| std::fs::read(p).with_context(|| format!("cannot read {}", p.display()));
    if let Some(dir) = &a.kitti {
        let id = a.frame.as_deref().context("--frame is required with --kitti")?;
        let k = KittiDir::new(dir);
        let calib = k.calib(id)?.calibration();
        let left = read(&dir.join("image_2").join(format!("{id}.png")))?;
        if k.has_stereo(id) {
            let right = read(&dir.join("image_3").join(format!("{id}.png")))?;
            return Ok((id.to_string(), left, Some(right), None, calib));
        }
        let frame = k.frame(id, max_dim)?;
        let FrameInput::Rgbd { depth, .. } = &frame.input else {
            bail!("frame {id}: expected RGB-D")
        };
        return Ok((id.to_string(), left, None, Some(image_io::encode_depth_png(depth)?), calib));
    }
    let left_path = a
        .left
        .as_deref()
        .context("give --left with --right or --depth, or --kitti DIR --frame ID")?;
    let calib = read_calib(a.calib.as_deref().context("--calib is required with --left")?)?;
    let id = left_path.file_stem().and_then(|s| s.to_str()).unwrap_or("frame").to_string();
    Ok((
        id,
        read(left_path)?,
        a.right.as_deref().map(read).transpose()?,
        a.depth.as_deref().map(read).transpose()?,
        calib,
    ))
}

/// A `farsight serve` child on ephemeral loopback ports; SIGKILLed if dropped before [`Spawned::stop`].
struct Spawned {
    child: std::process::Child,
    grpc: String,
    /// Kept open: the server must never write into a closed pipe.
    _stdout: std::io::BufReader<std::process::ChildStdout>,
}

impl Spawned {
    fn start(config: Option<&Path>, db: &Path) -> Result<Spawned> {
        use std::io::BufRead;
        let exe = std::env::current_exe().context("--spawn: cannot find this executable")?;
        let mut cmd = std::process::Command::new(exe);
        if let Some(c) = config {
            cmd.arg("--config").arg(c);
        }
        cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
            .arg(db)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped());
        let mut child = cmd.spawn().context("--spawn: cannot start farsight serve")?;
        let mut line = String::new();
        let out = child.stdout.take().context("--spawn: no stdout")?;
        let mut reader = std::io::BufReader::new(out);
        let read = reader.read_line(&mut line);
        let grpc = line.split_whitespace().find_map(|w| w.strip_prefix("grpc=")).map(str::to_string);
        match (read, grpc) {
            (Ok(_), Some(grpc)) => Ok(Spawned {
                child,
                grpc,
                _stdout: reader,
            }),
            _ => {
                let _ = child.kill();
                let status = child.wait().ok();
                bail!("--spawn: farsight serve did not start ({status:?}; see its log above)")
            }
        }
    }

    /// SIGTERM, then up to 30 s for a clean exit.
    fn stop(mut self) -> Result<std::process::ExitStatus> {
        let pid = libc::pid_t::try_from(self.child.id()).context("pid")?;
        // SAFETY: kill(2) on our own child's pid; no memory is involved.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
        let start = std::time::Instant::now();
        loop {
            if let Some(s) = self.child.try_wait()? {
                return Ok(s);
            }
            if start.elapsed() > std::time::Duration::from_secs(30) {
                bail!("--spawn: the server did not exit within 30 s of SIGTERM");
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }
}

impl Drop for Spawned {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn load_cmd(cli_config: Option<&Path>, cfg: &Config, a: &LoadArgs) -> Result<()> {
    let rpc: farsight::load::Rpc = a.rpc.parse().map_err(anyhow::Error::msg)?;
    let request = |input: &InputArgs| -> Result<farsight::proto::v1::DetectRequest> {
        use farsight::proto::v1 as pb;
        let (frame_id, left, right, depth, c) = client_inputs(input, cfg.limits.max_dim as u32)?;
        let image = |b: Vec<u8>| pb::Image {
            data: Some(pb::image::Data::Encoded(b)),
        };
        Ok(pb::DetectRequest {
            camera_id: a.camera_id.clone(),
            frame_id,
            left: Some(image(left)),
            right: right.map(image),
            depth: depth.map(|d| pb::Depth {
                data: Some(pb::depth::Data::PngU16(d)),
            }),
            calibration: Some(pb::Calibration {
                fx: c.fx,
                fy: c.fy,
                cx: c.cx,
                cy: c.cy,
                baseline_m: c.baseline_m,
            }),
            options: Some(pb::DetectOptions {
                mode: a.mode.clone(),
                ..Default::default()
            }),
        })
    };
    let requests = match (&a.input.kitti, &a.input.frame) {
        // --kitti without --frame: every frame of the folder, in turn.
        (Some(dir), None) => KittiDir::new(dir)
            .frame_ids()?
            .into_iter()
            .map(|id| {
                request(&InputArgs {
                    left: None,
                    right: None,
                    depth: None,
                    calib: None,
                    kitti: Some(dir.clone()),
                    frame: Some(id),
                })
            })
            .collect::<Result<Vec<_>>>()?,
        _ if a.input.kitti.is_some() || a.input.left.is_some() => vec![request(&a.input)?],
        _ => {
            let (w, h) = a
                .synthetic
                .split_once('x')
                .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
                .with_context(|| format!("--synthetic: {:?} is not WIDTHxHEIGHT", a.synthetic))?;
            vec![farsight::load::synthetic_request(w, h, &a.camera_id, &a.mode)?]
        }
    };
    let spawned = if a.spawn {
        let db =
            a.db.clone()
                .unwrap_or_else(|| std::env::temp_dir().join(format!("farsight-load-{}.db", std::process::id())));
        Some(Spawned::start(cli_config, &db)?)
    } else {
        None
    };
    let opts = farsight::load::LoadOptions {
        server: spawned.as_ref().map_or(a.server.clone(), |s| format!("http://{}", s.grpc)),
        streams: a.streams,
        duration: std::time::Duration::try_from_secs_f64(a.seconds)
            .map_err(|_| anyhow::anyhow!("--seconds: {} is not a duration", a.seconds))?,
        rpc,
        requests,
        frame_timeout: std::time::Duration::from_millis(a.frame_timeout_ms.max(1)),
        backoff: std::time::Duration::from_millis(a.backoff_ms),
        pid: spawned.as_ref().map(|s| s.child.id()).or(a.pid),
    };
    let report = runtime()?.block_on(farsight::load::run(&opts))?;
    let exit = spawned.map(Spawned::stop).transpose()?;
    print!("{}", report.table());
    if let Some(s) = exit {
        println!("  spawned server exited: {s}");
    }
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?).with_context(|| format!("--json: cannot write {}", p.display()))?;
    }
    let bad = report.unexpected_codes();
    if !bad.is_empty() {
        bail!(
            "answers other than OK/RESOURCE_EXHAUSTED: {bad:?}; first messages: {:?}",
            report.unexpected
        );
    }
    if exit.is_some_and(|s| !s.success()) {
        bail!("the spawned server exited with {exit:?}");
    }
    Ok(())
}

fn soak_cmd(cfg: &Config, a: &SoakArgs) -> Result<()> {
    use farsight::learner::{store::Store, Learners, Observation};
    use std::io::Write;
    let cfg = cfg.clone();
    runtime()?.block_on(async move {
        let store = Store::open(&a.db, false).await?;
        let learners = Learners::new(&cfg.learner, cfg.tiling.max_tiles, store.load_all().await?);
        let mut seed: u64 = 0x9E37_79B9_7F4A_7C15 ^ u64::from(std::process::id());
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut n = 0u64;
        while a.frames == 0 || n < a.frames {
            let (params, _) = learners.params(&a.camera_id);
            let score = 0.3 + 0.6 * rnd();
            let obs = Observation {
                score,
                straightness: 0.5 + 0.5 * rnd(),
                openness: 0.5 + 0.5 * rnd(),
                visibility: 0.5 + 0.5 * rnd(),
                far_share: rnd(),
                sr_on: score > params.threshold,
                sr_path_ms: 300.0 * rnd(),
            };
            learners.observe(&a.camera_id, obs);
            let (states, history) = learners.take_pending();
            store.save(&states, &history).await?;
            if let Some(s) = states.iter().find(|s| s.camera_id == a.camera_id) {
                println!("committed {} {} {}", s.camera_id, s.frames_seen, s.threshold);
                let _ = std::io::stdout().flush();
            }
            n += 1;
        }
        store.close().await;
        anyhow::Ok(())
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let run = || -> Result<()> {
        let cfg = Config::load(cli.config.as_deref())?;
        init_tracing(&cfg);
        match &cli.cmd {
            Cmd::Detect(a) => detect(&cfg, a),
            Cmd::Eval(a) => eval_cmd(&cfg, a),
            Cmd::Bench(a) => bench_cmd(&cfg, a),
            Cmd::Serve(a) => serve_cmd(cfg, a),
            Cmd::Client(a) => client_cmd(&cfg, a),
            Cmd::Load(a) => load_cmd(cli.config.as_deref(), &cfg, a),
            Cmd::SoakLearner(a) => soak_cmd(&cfg, a),
        }
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let msg: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("error: {}", msg.join(": "));
            ExitCode::FAILURE
        }
    }
}
