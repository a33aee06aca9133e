//! `farsight learner export | import | merge`: learned state between databases and sidecars
//! (the document: [`crate::learner::transfer`]). A database is read or written directly
//! (`--db`), a running sidecar through `ExportLearner` / `ImportLearner` (`--server`).

use std::collections::HashSet;
use std::io::Read as _;
use std::path::{Path, PathBuf};

use clap::{Args, Subcommand, ValueEnum};

use crate::commands::args::{self, ArgsError, TlsArgs};
use crate::config::Config;
use crate::learner::store::{DbLock, Retention, Store, StoreError};
use crate::learner::transfer::{self, ImportOptions, LearnerDocument, Limits, TransferError};
use crate::learner::{CameraLearner, LearnerConfig};
use crate::proto::v1 as pb;
use crate::serve::client::{self, ClientError, ClientTls};

#[derive(Debug, thiserror::Error)]
pub enum LearnerCmdError {
    #[error(transparent)]
    Transfer(#[from] TransferError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error("{rpc}: {code:?}: {message}")]
    Rpc {
        rpc: &'static str,
        code: tonic::Code,
        message: String,
    },
    #[error("{what}: {detail}")]
    Input { what: String, detail: String },
    #[error(transparent)]
    Args(#[from] ArgsError),
}

/// Where learned state is: a database file or a running sidecar.
#[derive(Debug, Clone)]
pub enum Target {
    Db(PathBuf),
    Server { url: String, tls: ClientTls },
}

impl Target {
    fn name(&self) -> String {
        match self {
            Target::Db(p) => p.display().to_string(),
            Target::Server { url, .. } => url.clone(),
        }
    }
}

fn rpc_err(rpc: &'static str) -> impl Fn(tonic::Status) -> LearnerCmdError {
    move |s| LearnerCmdError::Rpc {
        rpc,
        code: s.code(),
        message: s.message().to_string(),
    }
}

/// Opens an existing database (export must not create an empty one).
async fn open_existing(db: &Path) -> Result<Store, LearnerCmdError> {
    if !db.is_file() {
        return Err(LearnerCmdError::Input {
            what: "--db".into(),
            detail: format!("{}: no such database file", db.display()),
        });
    }
    Ok(Store::open(db, false).await?)
}

/// The document of every camera, or of `camera`.
pub async fn export(target: &Target, camera: Option<&str>) -> Result<LearnerDocument, LearnerCmdError> {
    match target {
        Target::Db(db) => {
            let store = open_existing(db).await?;
            let all = store.load_all().await;
            store.close().await;
            let all = all?;
            let cameras: Vec<CameraLearner> = match camera {
                None => all,
                Some(c) => {
                    let names: Vec<String> = all.iter().map(|l| l.camera_id.clone()).collect();
                    let one: Vec<CameraLearner> = all.into_iter().filter(|l| l.camera_id == c).collect();
                    if one.is_empty() {
                        return Err(LearnerCmdError::Input {
                            what: "--camera".into(),
                            detail: format!(
                                "no learned state for {c:?} in {} (cameras there: {})",
                                db.display(),
                                names.join(", ")
                            ),
                        });
                    }
                    one
                }
            };
            Ok(transfer::export(&cameras, &format!("learner export --db {}", db.display())))
        }
        Target::Server { url, tls } => {
            let mut c = client::perception(url, tls).await?;
            let r = c
                .export_learner(pb::ExportLearnerRequest {
                    camera_id: camera.unwrap_or_default().to_string(),
                })
                .await
                .map_err(rpc_err("ExportLearner"))?
                .into_inner();
            // The sidecar's document, checked as any other (a newer sidecar could write a newer version).
            let limits = Limits {
                max_tiles: usize::MAX,
                max_camera_id_len: usize::MAX,
            };
            Ok(transfer::parse(&format!("ExportLearner on {url}"), &r.json, &limits)?)
        }
    }
}

/// Reads a document file (`-` = standard input).
pub fn read_document(path: &Path) -> Result<String, LearnerCmdError> {
    let input = |detail: String| LearnerCmdError::Input {
        what: path.display().to_string(),
        detail,
    };
    let text = if path.as_os_str() == "-" {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut std::io::stdin().take(transfer::MAX_DOCUMENT_BYTES as u64 + 1), &mut s)
            .map_err(|e| input(format!("cannot read standard input: {e}")))?;
        s
    } else {
        let len = std::fs::metadata(path).map_err(|e| input(format!("cannot read: {e}")))?.len();
        if len > transfer::MAX_DOCUMENT_BYTES as u64 {
            return Err(input(format!("{len} bytes, at most {}", transfer::MAX_DOCUMENT_BYTES)));
        }
        std::fs::read_to_string(path).map_err(|e| input(format!("cannot read: {e}")))?
    };
    Ok(text)
}

/// One imported camera, as its destination now holds it.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportedCamera {
    pub camera_id: String,
    pub phase: String,
    pub threshold: f64,
    pub frames_seen: u64,
}

impl From<&CameraLearner> for ImportedCamera {
    fn from(l: &CameraLearner) -> Self {
        ImportedCamera {
            camera_id: l.camera_id.clone(),
            phase: l.phase.as_str().into(),
            threshold: l.threshold(),
            frames_seen: l.frames_seen,
        }
    }
}

/// What an import did.
#[derive(Debug)]
pub struct Imported {
    pub target: String,
    pub cameras: Vec<ImportedCamera>,
}

/// Imports the document `text` (named `origin` in errors). Into a database: the database must
/// be used by nothing else (its lock, see [`DbLock`]), and everything goes in one transaction
/// with a history row per camera. Into a sidecar: `ImportLearner`.
pub async fn import(
    target: &Target,
    origin: &str,
    text: &str,
    opts: &ImportOptions,
    learner: &LearnerConfig,
    limits: &Limits,
) -> Result<Imported, LearnerCmdError> {
    match target {
        Target::Db(db) => {
            let doc = transfer::parse(origin, text, limits)?;
            if let Some(dir) = db.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).map_err(|e| StoreError::Open {
                    path: db.display().to_string(),
                    detail: format!("cannot create {}: {e}", dir.display()),
                })?;
            }
            let _lock = DbLock::acquire(db)?;
            let store = Store::open(db, false).await?.with_retention(Retention::of(learner)).await?;
            let r = async {
                let existing: HashSet<_> = store.camera_ids().await?.into_iter().collect();
                let (states, history) = transfer::plan_import(origin, &doc, opts, limits, &existing, &db.display().to_string(), learner)?;
                store.save(&states, &history).await?;
                Ok::<_, LearnerCmdError>(states)
            }
            .await;
            store.close().await;
            Ok(Imported {
                target: db.display().to_string(),
                cameras: r?.iter().map(ImportedCamera::from).collect(),
            })
        }
        Target::Server { url, tls } => {
            // Checked here first, so a bad file is named as the file rather than as `json`.
            let unchecked = Limits {
                max_tiles: usize::MAX,
                max_camera_id_len: usize::MAX,
            };
            transfer::parse(origin, text, &unchecked)?;
            let mut c = client::perception(url, tls).await?;
            let r = c
                .import_learner(pb::ImportLearnerRequest {
                    json: text.to_string(),
                    as_camera_id: opts.rename.clone().unwrap_or_default(),
                    phase: opts.phase.map(|p| p.as_str().to_string()).unwrap_or_default(),
                    replace: opts.replace,
                })
                .await
                .map_err(rpc_err("ImportLearner"))?
                .into_inner();
            let cameras = r
                .cameras
                .into_iter()
                .map(|s| ImportedCamera {
                    camera_id: s.camera_id,
                    phase: s.phase,
                    threshold: s.threshold,
                    frames_seen: s.frames_seen,
                })
                .collect();
            Ok(Imported {
                target: target.name(),
                cameras,
            })
        }
    }
}

/// Merges document files into one seed camera `name` (see [`transfer::merge`]).
pub fn merge(files: &[PathBuf], camera: Option<&str>, name: &str, limits: &Limits) -> Result<LearnerDocument, LearnerCmdError> {
    let mut docs = Vec::with_capacity(files.len());
    for f in files {
        let origin = f.display().to_string();
        let doc = transfer::parse(&origin, &read_document(f)?, limits)?;
        docs.push((origin, doc));
    }
    Ok(transfer::merge(&docs, camera, name)?)
}

// ---- the `farsight learner` commands -----------------------------------------------------------

#[derive(Debug, Clone, Subcommand)]
pub enum LearnerCmd {
    /// Print the learned state of every camera (or of --camera) as a versioned JSON document.
    Export(LearnerExportArgs),
    /// Write a document's cameras into a database (used by nothing else) or a running sidecar
    /// (started with --allow-import), all in one transaction.
    Import(LearnerImportArgs),
    /// Combine cameras of several documents into one seed camera: the median of each parameter.
    Merge(LearnerMergeArgs),
}

/// A learner database, or a running sidecar.
#[derive(Debug, Clone, Args)]
pub struct LearnerTargetArgs {
    /// Learner SQLite database (default: learner.db, else ~/.local/state/farsight/learner.db).
    #[arg(long, conflicts_with = "server")]
    pub db: Option<PathBuf>,
    /// A running sidecar's gRPC address instead of a database (https:// for TLS, with --tls-ca).
    #[arg(long)]
    pub server: Option<String>,
    #[command(flatten)]
    pub tls: TlsArgs,
}

#[derive(Debug, Clone, Args)]
pub struct LearnerExportArgs {
    #[command(flatten)]
    pub target: LearnerTargetArgs,
    /// Only this camera.
    #[arg(long)]
    pub camera: Option<String>,
    /// Write the document here instead of standard output.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ImportPhase {
    Learn,
    Optimize,
}

#[derive(Debug, Clone, Args)]
pub struct LearnerImportArgs {
    #[command(flatten)]
    pub target: LearnerTargetArgs,
    /// The document (`-` = standard input).
    pub file: PathBuf,
    /// Import the document's only camera under this camera id.
    #[arg(long = "as", value_name = "CAMERA")]
    pub as_camera: Option<String>,
    /// Start the imported cameras in this phase (default: the document's).
    #[arg(long, value_enum)]
    pub phase: Option<ImportPhase>,
    /// Overwrite cameras that already have learned state.
    #[arg(long)]
    pub replace: bool,
}

#[derive(Debug, Clone, Args)]
pub struct LearnerMergeArgs {
    /// Learner documents (`-` = standard input).
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Only cameras with this id.
    #[arg(long)]
    pub camera: Option<String>,
    /// Camera id of the seed.
    #[arg(long = "as", value_name = "CAMERA", default_value = "fleet-seed")]
    pub as_camera: String,
    /// Write the seed here instead of standard output.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl LearnerTargetArgs {
    pub fn target(&self, cfg: &Config) -> Target {
        match (&self.server, &self.db) {
            (Some(url), _) => Target::Server {
                url: url.clone(),
                tls: self.tls.client(),
            },
            (None, Some(db)) => Target::Db(db.clone()),
            (None, None) => Target::Db(cfg.learner.db_path()),
        }
    }
}

/// `farsight learner export | import | merge`.
pub fn command(cfg: &Config, cmd: &LearnerCmd) -> Result<(), LearnerCmdError> {
    let limits = Limits {
        max_tiles: cfg.tiling.max_tiles,
        max_camera_id_len: cfg.server.max_camera_id_len,
    };
    match cmd {
        LearnerCmd::Export(a) => {
            let target = a.target.target(cfg);
            let doc = args::runtime()?.block_on(export(&target, a.camera.as_deref()))?;
            Ok(args::write_or_print(a.out.as_deref(), &doc.to_json())?)
        }
        LearnerCmd::Import(a) => {
            let target = a.target.target(cfg);
            let text = read_document(&a.file)?;
            let opts = ImportOptions {
                rename: a.as_camera.clone(),
                phase: a.phase.map(|p| match p {
                    ImportPhase::Learn => crate::learner::Phase::Learn,
                    ImportPhase::Optimize => crate::learner::Phase::Optimize,
                }),
                replace: a.replace,
            };
            let origin = a.file.display().to_string();
            let done = args::runtime()?.block_on(import(&target, &origin, &text, &opts, &cfg.learner, &limits))?;
            for c in &done.cameras {
                println!(
                    "imported {} into {}: phase {}, threshold {:.4}, {} frames seen",
                    c.camera_id, done.target, c.phase, c.threshold, c.frames_seen
                );
            }
            Ok(())
        }
        LearnerCmd::Merge(a) => {
            let doc = merge(&a.files, a.camera.as_deref(), &a.as_camera, &limits)?;
            Ok(args::write_or_print(a.out.as_deref(), &doc.to_json())?)
        }
    }
}
