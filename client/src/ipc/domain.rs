//! The project's iceoryx2 domain: the ONE place that builds the iceoryx2 [`Config`] and the service
//! type every node of the project (service, sampler threads, workers, clients, benches, the load
//! harness) uses, so that every file they create is owner-only.
//!
//! What iceoryx2 0.10 creates, and how it is made owner-only here (read from its sources):
//! - `/dev/shm/{prefix}…`: dynamic service configs, data segments, connections and event
//!   counters. iceoryx2 creates each with mode 0200 and `fchmod`s it to 0600 once initialised;
//!   the process umask plays no part (an explicit `fchmod`), and these are owner-only already.
//! - The global management segment (a node counter). With `ipc::Service` it is
//!   `/dev/shm/{prefix}…_node.0_10_0.global_mgmt`, created with *global access*: `fchmod` 0666,
//!   hard-coded (`enable_global_access(true)`, not configurable, umask-proof). Any local user could
//!   overwrite it, after which no node could be created ("UnableToGenerateUniqueNodeId"). A chmod
//!   after the fact would race with an attacker who opens it in between and keeps the descriptor.
//!   So the project uses its own service type, [`ShmService`]: `ipc::Service` in every respect
//!   except that its *persistent* dynamic storage (used only by that segment) is iceoryx2's
//!   file-backed storage, which puts the file under the root path below instead of `/dev/shm`.
//! - Under the root path (`{root}/services`, `{root}/nodes`, file locks, Unix sockets): files
//!   0400/0600 but directories 0750/0755. The root directory itself is created (or required)
//!   0700 and owned by the current user, so nothing under it is reachable by anybody else, the
//!   0666 management file included.
//!
//! The root is `$JM2D_IPC_ROOT`, else `/tmp/jm2d-{uid}`; the `/dev/shm` prefix is derived from it
//! (`jm2d_{hash of root}_`), so two roots never share a file. A service, its workers and its
//! clients must use the same root: [`crate::ServiceProcess`] passes it to the service it starts,
//! and the service passes it to its workers (they inherit the environment).
//!
//! Consequence: only processes of the service's user can connect (iceoryx2 0.10 has no group
//! mode: its files are owner-only or, with the `dev_permissions` feature, world-writable). See
//! the README, "Access from another user".

use std::fmt::Debug;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeBuilder, NodeCreationFailure};
use iceoryx2::prelude::{FileName, SemanticString, SignalHandlingMode};
use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::*;

use super::headers::fnv1a;
use super::services::{IpcError, IpcErrorKind};

/// Environment variable naming the root directory of the domain.
pub const ROOT_ENV: &str = "JM2D_IPC_ROOT";

/// Where POSIX shared memory objects live on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// The project's iceoryx2 service type: `ipc::Service`, except for the persistent dynamic storage
/// (only used for the global management segment), which is a file under the private root path
/// instead of a world-writable shared memory object (see the module docs).
#[derive(Debug, Clone)]
pub struct ShmService {}

impl iceoryx2::service::Service for ShmService {
    type StaticStorage = static_storage::recommended::Ipc;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::file::Storage<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory = resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = zero_copy_connection::recommended::Ipc;
    type Event = event::recommended::Ipc;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> =
        arc_sync_policy::single_threaded::SingleThreaded<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl iceoryx2::service::internal::ServiceInternal<ShmService> for ShmService {}

/// The domain of this process: its root directory and `/dev/shm` prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Domain {
    /// Private (0700) directory of every non-shm file.
    pub root: PathBuf,
    /// Prefix of every file name (in `/dev/shm` and under the root).
    pub prefix: String,
}

impl Domain {
    /// The domain of `root`.
    pub fn new(root: &Path) -> Self {
        let prefix = format!(
            "jm2d_{:08x}_",
            fnv1a(root.as_os_str().as_encoded_bytes()) as u32
        );
        Self {
            root: root.to_path_buf(),
            prefix,
        }
    }

    /// `$JM2D_IPC_ROOT`, else `/tmp/jm2d-{uid}`.
    pub fn from_env() -> Self {
        let root = std::env::var_os(ROOT_ENV)
            .filter(|r| !r.is_empty())
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(format!("/tmp/jm2d-{}", euid())));
        Self::new(&root)
    }

    /// The files of this domain in `/dev/shm` (paths), for checks and clean-up.
    pub fn shm_files(&self) -> Vec<PathBuf> {
        std::fs::read_dir(SHM_DIR)
            .map(|d| {
                d.flatten()
                    .filter(|e| e.file_name().to_string_lossy().starts_with(&self.prefix))
                    .map(|e| e.path())
                    .collect()
            })
            .unwrap_or_default()
    }

    /// What to do about a permission or stale-state problem in this domain (part of error texts);
    /// `stale`: also how to clear what a killed service left.
    pub fn advice(&self, stale: bool) -> String {
        let me = euid();
        let root = self.root.display();
        let owner = std::fs::symlink_metadata(&self.root).map(|m| m.uid()).ok();
        let mut s = match owner {
            Some(o) if o != me => format!(
                "{root} belongs to uid {o}, this process is uid {me}: run as the service's user \
                 (uid {o}; README: \"Access from another user\")"
            ),
            _ => format!(
                "the service's files are owner-only: run as the service's user (this process is \
                 uid {me}; a service started with another {ROOT_ENV} is in another domain)"
            ),
        };
        // Names of this domain taken in /dev/shm by another user than the domain's owner.
        let owner = owner.unwrap_or(me);
        let foreign: Vec<String> = self
            .shm_files()
            .iter()
            .filter_map(|p| {
                let uid = std::fs::symlink_metadata(p).ok()?.uid();
                (uid != owner).then(|| format!("{} (uid {uid})", p.display()))
            })
            .collect();
        if !foreign.is_empty() {
            s.push_str(&format!(
                "; {} file(s) of another user squat this domain's names, e.g. {} (remove them as \
                 root, or use another {ROOT_ENV})",
                foreign.len(),
                foreign[..foreign.len().min(2)].join(", ")
            ));
        }
        if stale {
            s.push_str(&format!(
                "; stale files of a killed service: stop every jm2d process of this user, then \
                 remove {root} and {SHM_DIR}/{}*",
                self.prefix
            ));
        }
        s
    }

    /// Creates the root directory 0700 (or checks it: a directory, not a symlink, owned by this
    /// user; group/other bits are removed) and builds the iceoryx2 config of the domain.
    pub fn config(&self) -> Result<Config, IpcError> {
        self.ensure_root()?;
        let mut cfg = Config::default();
        let mut root = self.root.as_os_str().as_encoded_bytes().to_vec();
        if root.last() != Some(&b'/') {
            root.push(b'/');
        }
        let root = iceoryx2::prelude::Path::new(&root).map_err(|e| {
            self.access_error(format!(
                "{} is no valid iceoryx2 path: {e:?}",
                self.root.display()
            ))
        })?;
        cfg.global.set_root_path(&root);
        cfg.global.prefix = FileName::new(self.prefix.as_bytes()).map_err(|e| {
            self.access_error(format!(
                "{} is no valid file-name prefix: {e:?}",
                self.prefix
            ))
        })?;
        Ok(cfg)
    }

    fn access_error(&self, detail: String) -> IpcError {
        IpcError {
            context: format!("IPC root {}", self.root.display()),
            kind: IpcErrorKind::Access(detail),
        }
    }

    fn ensure_root(&self) -> Result<(), IpcError> {
        let root = &self.root;
        if !root.is_absolute() {
            return Err(self.access_error(format!("{ROOT_ENV} must be an absolute path")));
        }
        let meta = match std::fs::symlink_metadata(root) {
            Ok(m) => m,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                if let Some(parent) = root.parent() {
                    std::fs::create_dir_all(parent).map_err(|e| {
                        self.access_error(format!("creating {}: {e}", parent.display()))
                    })?;
                }
                match std::fs::DirBuilder::new().mode(0o700).create(root) {
                    Ok(()) => {}
                    // Another process of the domain created it at the same time: checked below.
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                    Err(e) => {
                        return Err(self.access_error(format!("creating the directory: {e}")));
                    }
                }
                std::fs::symlink_metadata(root)
                    .map_err(|e| self.access_error(format!("reading its metadata: {e}")))?
            }
            Err(e) => {
                return Err(
                    self.access_error(format!("reading its metadata: {e}; {}", self.advice(false)))
                );
            }
        };
        if !meta.file_type().is_dir() {
            return Err(self.access_error(format!(
                "is not a directory (a symlink or file): remove it or set {ROOT_ENV}"
            )));
        }
        if meta.uid() != euid() {
            return Err(self.access_error(format!("permission denied: {}", self.advice(false))));
        }
        if meta.mode() & 0o077 != 0 {
            std::fs::set_permissions(root, std::fs::Permissions::from_mode(0o700))
                .map_err(|e| self.access_error(format!("making it owner-only (0700): {e}")))?;
            tracing::warn!(
                root = %root.display(),
                mode = format!("{:o}", meta.mode() & 0o7777),
                "the IPC root was accessible to other users: made it 0700"
            );
        }
        Ok(())
    }
}

/// The effective user id of this process.
pub fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// The text of an access error without its context (added again where it is reported).
fn detail(e: IpcError) -> String {
    match e.kind {
        IpcErrorKind::Access(s) => s,
        other => other.to_string(),
    }
}

static DOMAIN: OnceLock<(Domain, Result<Config, String>)> = OnceLock::new();

fn state() -> &'static (Domain, Result<Config, String>) {
    DOMAIN.get_or_init(|| {
        let d = Domain::from_env();
        let c = d.config().map_err(detail);
        (d, c)
    })
}

/// Fixes the root of this process's domain before first use (instead of `$JM2D_IPC_ROOT`);
/// services started with [`crate::ServiceProcess`] get the same root. Fails if the domain is
/// in use already with another root.
pub fn init_domain(root: &Path) -> Result<&'static Domain, IpcError> {
    let d = Domain::new(root);
    let got = DOMAIN.get_or_init(|| {
        let c = d.config().map_err(detail);
        (d.clone(), c)
    });
    if got.0 != d {
        return Err(IpcError::protocol(
            "init_domain",
            format!(
                "the domain of this process is {} already",
                got.0.root.display()
            ),
        ));
    }
    Ok(&got.0)
}

/// The domain of this process (`$JM2D_IPC_ROOT`, else `/tmp/jm2d-{uid}`, unless [`init_domain`]).
pub fn domain() -> &'static Domain {
    &state().0
}

/// The iceoryx2 config of this process's domain (its root directory is checked once).
pub fn ipc_config() -> Result<&'static Config, IpcError> {
    let (d, c) = state();
    c.as_ref().map_err(|e| d.access_error(e.clone()))
}

/// Creates a node of the project's domain. Permission and stale-state failures say what to do.
pub fn create_node(
    context: &str,
    signals: SignalHandlingMode,
) -> Result<Node<ShmService>, IpcError> {
    let cfg = ipc_config()?;
    let d = domain();
    // Again at every node: iceoryx2 would recreate a removed root with mode 0750.
    d.ensure_root()?;
    NodeBuilder::new()
        .config(cfg)
        .signal_handling_mode(signals)
        .create::<ShmService>()
        .map_err(|e| {
            let why = match e {
                NodeCreationFailure::InsufficientPermissions => "permission denied",
                _ => "failed (permissions or stale state)",
            };
            IpcError {
                context: context.to_string(),
                kind: IpcErrorKind::Access(format!("{why} ({e:?}); {}", d.advice(true))),
            }
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefixes_differ_per_root_and_are_valid_file_names() {
        let a = Domain::new(Path::new("/tmp/jm2d-a"));
        let b = Domain::new(Path::new("/tmp/jm2d-b"));
        assert_ne!(a.prefix, b.prefix);
        assert!(FileName::new(a.prefix.as_bytes()).is_ok(), "{}", a.prefix);
    }

    #[test]
    fn a_root_of_another_user_or_a_symlink_is_refused_with_advice() {
        let base = std::env::temp_dir().join(format!("jm2d-domain-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        std::fs::create_dir_all(&base).expect("temp dir");
        // A symlink to a directory is refused (it could point anywhere).
        let target = base.join("target");
        std::fs::create_dir(&target).expect("dir");
        let link = base.join("link");
        std::os::unix::fs::symlink(&target, &link).expect("symlink");
        let e = Domain::new(&link).config().expect_err("a symlink root");
        assert!(e.to_string().contains("not a directory"), "{e}");
        // A world-readable root of our own is made 0700.
        std::fs::set_permissions(&target, std::fs::Permissions::from_mode(0o777)).expect("chmod");
        Domain::new(&target).config().expect("own root");
        let mode = std::fs::metadata(&target).expect("meta").mode() & 0o777;
        assert_eq!(mode, 0o700);
        // A fresh root is created 0700 whatever the umask.
        let fresh = base.join("fresh/root");
        Domain::new(&fresh).config().expect("fresh root");
        assert_eq!(
            std::fs::metadata(&fresh).expect("meta").mode() & 0o777,
            0o700
        );
        let _ = std::fs::remove_dir_all(&base);
    }
}
