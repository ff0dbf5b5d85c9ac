//! Where the shared real-track data lives: the one place for its variables, their defaults
//! and the folders inside. The tests' fixtures use it, and the examples and benchmarks
//! include this file (`#[path = "../tests/it/data_dirs.rs"]`), so a tool run from any folder
//! finds the same data.

// each crate that includes this file uses part of it
#![allow(dead_code)]

use std::path::PathBuf;

/// The variable that names the real tracks' folder.
pub const TRACKS_VAR: &str = "RACELINE_TRACKS";
/// The variable that names the folder of TUM's lines on the same tracks (the peer).
pub const PEER_VAR: &str = "RACELINE_PEER";
/// The F1TENTH copies of the circuits, inside the tracks folder: `<Name>` followed by
/// [`F1TENTH_CENTRE_LINE`] (the track) and [`F1TENTH_RACELINE`] (the F1TENTH repository's
/// raceline, where it has one).
pub const F1TENTH_COPIES: &str = "extra/f1tenth_racetracks";
/// How a copy's track file ends.
pub const F1TENTH_CENTRE_LINE: &str = "_centerline.csv";
/// How a copy's raceline file ends.
pub const F1TENTH_RACELINE: &str = "_raceline.csv";

/// The folder `var` names, or else `sub` of `../shared` beside the repository (not of the
/// working folder).
fn dir(var: &str, sub: &str) -> PathBuf {
    std::env::var_os(var).map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../shared")
            .join(sub)
    })
}

/// The real tracks' folder ([`TRACKS_VAR`], default `../shared/tracks`).
pub fn tracks() -> PathBuf {
    dir(TRACKS_VAR, "tracks")
}

/// The peer's folder ([`PEER_VAR`], default `../shared/peer`).
pub fn peer() -> PathBuf {
    dir(PEER_VAR, "peer")
}

/// TUM's iterative line of each circuit in the peer folder `peer`: the file in a circuit's
/// folder.
pub const PEER_LINE: &str = "iqp.csv";

/// The circuits the peer folder `peer` has TUM's iterative line for ([`PEER_LINE`]),
/// sorted; none when it cannot be read.
pub fn peer_circuits(peer: &std::path::Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(peer)
        .into_iter()
        .flatten()
        .filter_map(|e| {
            let p = e.ok()?.path();
            p.join(PEER_LINE)
                .is_file()
                .then(|| p.file_name()?.to_str().map(str::to_owned))?
        })
        .collect();
    names.sort();
    names
}

/// TUM's iterative line of the circuit `name` in the peer folder `peer`.
pub fn peer_line(peer: &std::path::Path, name: &str) -> PathBuf {
    peer.join(name).join(PEER_LINE)
}

/// The centre line of the F1TENTH copy of the circuit `name`, in the tracks folder `tracks`.
pub fn f1tenth_copy(tracks: &std::path::Path, name: &str) -> PathBuf {
    tracks
        .join(F1TENTH_COPIES)
        .join(format!("{name}{F1TENTH_CENTRE_LINE}"))
}

/// The F1TENTH repository's raceline on its copy of `name`, in the tracks folder `tracks`.
pub fn f1tenth_raceline(tracks: &std::path::Path, name: &str) -> PathBuf {
    tracks
        .join(F1TENTH_COPIES)
        .join(format!("{name}{F1TENTH_RACELINE}"))
}
