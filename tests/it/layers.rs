//! The layers of `src/` as `lib.rs` lists them, bottom first: no module of a layer names a
//! layer above it (`crate::<layer>` in code, comments aside), so the import graph between the
//! top-level modules has no circle.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

const SRC: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/src");

/// The top-level modules in the order `lib.rs` declares them.
fn layers() -> Vec<String> {
    let lib = std::fs::read_to_string(Path::new(SRC).join("lib.rs")).unwrap();
    lib.lines()
        .filter_map(|line| line.strip_prefix("pub mod ")?.strip_suffix(';'))
        .map(str::to_owned)
        .collect()
}

fn files_of(layer: &str) -> Vec<PathBuf> {
    let mut files = Vec::new();
    let single = Path::new(SRC).join(format!("{layer}.rs"));
    if single.is_file() {
        files.push(single);
    }
    let mut dirs = vec![Path::new(SRC).join(layer)];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            let path = entry.path();
            if path.is_dir() {
                dirs.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                files.push(path);
            }
        }
    }
    files
}

/// The layers `text` names as `crate::<layer>` or inside `crate::{…}`, comments aside.
fn named_layers(text: &str, layers: &[String]) -> BTreeSet<String> {
    let code: String = text
        .lines()
        .filter(|line| !line.trim_start().starts_with("//"))
        .collect::<Vec<_>>()
        .join("\n");
    let mut named = BTreeSet::new();
    for (at, _) in code.match_indices("crate::") {
        let rest = &code[at + "crate::".len()..];
        let heads: Vec<&str> = match rest.strip_prefix('{') {
            Some(group) => {
                let body = &group[..group.find('}').unwrap_or(group.len())];
                body.split(',').map(str::trim).collect()
            }
            None => vec![rest],
        };
        for head in heads {
            let name: String = head
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            if layers.contains(&name) {
                named.insert(name);
            }
        }
    }
    named
}

#[test]
fn no_layer_uses_a_layer_above_it() {
    let layers = layers();
    assert!(layers.len() >= 8, "lib.rs lists the layers: {layers:?}");
    let mut upward = Vec::new();
    for (rank, layer) in layers.iter().enumerate() {
        let files = files_of(layer);
        assert!(!files.is_empty(), "layer {layer} has no source file");
        for file in files {
            let text = std::fs::read_to_string(&file).unwrap();
            for used in named_layers(&text, &layers) {
                let used_rank = layers.iter().position(|l| *l == used).unwrap();
                if used_rank > rank {
                    upward.push(format!(
                        "{} (layer {layer}) uses {used}, a layer above it",
                        file.strip_prefix(SRC).unwrap().display()
                    ));
                }
            }
        }
    }
    assert!(upward.is_empty(), "{}", upward.join("\n"));
}

#[test]
fn every_source_file_belongs_to_a_listed_layer() {
    let layers = layers();
    for entry in std::fs::read_dir(SRC).unwrap().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name == "lib.rs" {
            continue;
        }
        let module = name.strip_suffix(".rs").unwrap_or(&name);
        assert!(
            layers.iter().any(|l| l == module),
            "src/{name} is not a layer listed in lib.rs"
        );
    }
}
