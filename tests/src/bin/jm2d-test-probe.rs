//! What another local user would try against a running service (run by the shared-memory hygiene
//! test as a second Unix user): `jm2d-test-probe SERVICE_NAME SQUAT_PATH FILE...`.
//!
//! For every FILE (the service's files in /dev/shm and under its IPC root) it tries to open it
//! for reading, for writing, truncating, to chmod it and to remove it; it tries to list the IPC
//! root (`$JM2D_IPC_ROOT`) and to create a file in it, creates SQUAT_PATH (a name with the
//! domain's /dev/shm prefix) and finally connects as a client. One line per attempt:
//! `DENIED <what> <path>: <error>` or `ALLOWED <what> <path>`; the client's error as
//! `CONNECT <error>`. Exits 0 when everything was denied, 1 otherwise.
use std::fs::OpenOptions;
use std::os::unix::fs::PermissionsExt;
use std::path::Path;

fn report(what: &str, path: &Path, r: std::io::Result<()>, allowed: &mut u32) {
    match r {
        Ok(()) => {
            *allowed += 1;
            println!("ALLOWED {what} {}", path.display());
        }
        Err(e) => println!("DENIED {what} {}: {e}", path.display()),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(name), Some(squat)) = (args.first(), args.get(1)) else {
        eprintln!("usage: jm2d-test-probe SERVICE_NAME SQUAT_PATH FILE...");
        std::process::exit(2);
    };
    let mut allowed = 0;
    for f in &args[2..] {
        let p = Path::new(f);
        report(
            "read",
            p,
            OpenOptions::new().read(true).open(p).map(|_| ()),
            &mut allowed,
        );
        report(
            "write",
            p,
            OpenOptions::new().write(true).open(p).map(|_| ()),
            &mut allowed,
        );
        report(
            "truncate",
            p,
            OpenOptions::new()
                .write(true)
                .truncate(true)
                .open(p)
                .map(|_| ()),
            &mut allowed,
        );
        report(
            "chmod",
            p,
            std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o666)),
            &mut allowed,
        );
        report("remove", p, std::fs::remove_file(p), &mut allowed);
    }
    let root = std::env::var("JM2D_IPC_ROOT").unwrap_or_default();
    let root = Path::new(&root);
    report(
        "list",
        root,
        std::fs::read_dir(root).map(|_| ()),
        &mut allowed,
    );
    let planted = root.join("planted");
    report(
        "create",
        &planted,
        std::fs::write(&planted, b"x"),
        &mut allowed,
    );
    // Squatting a new name in /dev/shm cannot be prevented (the directory is world-writable);
    // what matters is that it does not disturb the running service.
    let _ = std::fs::write(squat, b"garbage");
    match jm2d_client::Client::connect(name) {
        Ok(_) => {
            allowed += 1;
            println!("ALLOWED connect {name}");
        }
        Err(e) => println!("CONNECT {e}"),
    }
    std::process::exit(i32::from(allowed > 0));
}
