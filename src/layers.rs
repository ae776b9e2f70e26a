//! The layer order of the crate's modules, and the test that keeps every import pointing
//! down it (ARCHITECTURE.md, "Layers").
//!
//! [`LAYERS`] lists the top-level modules from the bottom up: a module may name (through
//! `crate::`, `$crate::` or a `super::` chain that reaches the crate root) itself and the
//! modules before it, never one after it. [`ONLY`] lists the outside crates that only one
//! module may name. The test reads every `src/**/*.rs` file, with comments and string and
//! character literals blanked out, and names the file, line and edge of every violation.

/// The top-level modules, lowest layer first.
pub(crate) const LAYERS: &[&str] = &[
    "geom",
    "cursor",
    "log",
    "labels",
    "import",
    "sim",
    "inspect",
    "regions",
    "raster",
    "places",
    "pool",
    "query",
    "saved_queries",
    "model",
    "tagger",
    "index",
    "train",
    "eval",
    "retrieval",
    "render",
    "export",
    "report",
    "cli",
];

/// Outside crates, and the one module that may name each.
pub(crate) const ONLY: &[(&str, &str)] = &[
    ("candle_core", "model"),
    ("candle_nn", "model"),
    ("gemm", "model"),
    ("tantivy", "index"),
    ("mcap", "log"),
    ("foxglove", "log"),
    ("arrow_ipc", "import"),
    ("arrow_array", "import"),
    ("arrow_buffer", "import"),
    ("arrow_schema", "import"),
];

/// The files outside the layers: the crate root, the binary and this test.
const OUTSIDE: &[&str] = &["lib.rs", "main.rs", "layers.rs"];

/// `source` with comments, string literals (plain, byte, raw) and character literals
/// replaced by spaces, newlines kept, so that byte offsets and lines stay those of the file.
fn code_only(source: &str) -> String {
    let b = source.as_bytes();
    let mut out = b.to_vec();
    let blank = |out: &mut Vec<u8>, from: usize, to: usize| {
        for c in &mut out[from..to.min(b.len())] {
            if *c != b'\n' {
                *c = b' ';
            }
        }
    };
    let ident = |c: u8| c.is_ascii_alphanumeric() || c == b'_';
    let mut i = 0;
    while i < b.len() {
        let prev_ident = i > 0 && ident(b[i - 1]);
        if b[i..].starts_with(b"//") {
            let end = b[i..].iter().position(|&c| c == b'\n').map_or(b.len(), |p| i + p);
            blank(&mut out, i, end);
            i = end;
        } else if b[i..].starts_with(b"/*") {
            // Block comments nest.
            let (mut depth, mut j) = (0usize, i);
            while j < b.len() {
                if b[j..].starts_with(b"/*") {
                    depth += 1;
                    j += 2;
                } else if b[j..].starts_with(b"*/") {
                    depth -= 1;
                    j += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    j += 1;
                }
            }
            blank(&mut out, i, j);
            i = j;
        } else if !prev_ident && (b[i] == b'r' || b[i..].starts_with(b"br")) && {
            let s = if b[i] == b'r' { i + 1 } else { i + 2 };
            let hashes = b[s..].iter().take_while(|&&c| c == b'#').count();
            b.get(s + hashes) == Some(&b'"')
        } {
            let s = if b[i] == b'r' { i + 1 } else { i + 2 };
            let hashes = b[s..].iter().take_while(|&&c| c == b'#').count();
            let mut close = vec![b'"'];
            close.extend(std::iter::repeat_n(b'#', hashes));
            let body = s + hashes + 1;
            let end = b[body..]
                .windows(close.len())
                .position(|w| w == close.as_slice())
                .map_or(b.len(), |p| body + p + close.len());
            blank(&mut out, i, end);
            i = end;
        } else if b[i] == b'"' {
            let mut j = i + 1;
            while j < b.len() && b[j] != b'"' {
                j += if b[j] == b'\\' { 2 } else { 1 };
            }
            blank(&mut out, i, j + 1);
            i = j + 1;
        } else if b[i] == b'\'' {
            // A character literal ('a', '\n', '\u{..}', '"'), else a lifetime or label.
            let end = if b.get(i + 1) == Some(&b'\\') {
                b[i + 2..].iter().position(|&c| c == b'\'').map(|p| i + 2 + p + 1)
            } else {
                let ch = source[i + 1..].chars().next().map_or(1, char::len_utf8);
                (b.get(i + 1 + ch) == Some(&b'\'')).then_some(i + 2 + ch)
            };
            match end {
                Some(end) => {
                    blank(&mut out, i, end);
                    i = end;
                }
                None => i += 1,
            }
        } else {
            i += 1;
        }
    }
    String::from_utf8(out).expect("only ASCII bytes were replaced")
}

/// The top-level names a file's code refers to through paths from the crate root, with
/// the line of each: `crate::a`, `$crate::a`, every item of `crate::{a, b::c}`, and
/// `super::` chains that climb to the root (from the file's module path `module`, and
/// the inline `mod name { .. }` blocks around the path).
fn root_references(code: &str, module: &[String]) -> Vec<(usize, String)> {
    let b = code.as_bytes();
    let ident = |c: u8| c.is_ascii_alphanumeric() || c == b'_';
    let word_at = |i: usize| -> &str {
        let n = b[i..].iter().take_while(|&&c| ident(c)).count();
        &code[i..i + n]
    };
    let skip_ws = |mut i: usize| {
        while i < b.len() && b[i].is_ascii_whitespace() {
            i += 1;
        }
        i
    };
    let line_of = |i: usize| 1 + b[..i].iter().filter(|&&c| c == b'\n').count();
    let mut out = Vec::new();
    // The names right after the root at `i` (past its `::`): one, or a `{ .. }` group's.
    let after_root = |i: usize, out: &mut Vec<(usize, String)>| {
        let i = skip_ws(i);
        if b.get(i) == Some(&b'{') {
            let (mut depth, mut j, mut item_start) = (0usize, i, true);
            while j < b.len() {
                match b[j] {
                    b'{' => {
                        depth += 1;
                        if depth == 1 {
                            item_start = true;
                        }
                    }
                    b'}' => {
                        depth -= 1;
                        if depth == 0 {
                            break;
                        }
                    }
                    b',' if depth == 1 => item_start = true,
                    c if depth == 1 && item_start && ident(c) => {
                        out.push((line_of(j), word_at(j).to_string()));
                        item_start = false;
                    }
                    c if !c.is_ascii_whitespace() => item_start = false,
                    _ => {}
                }
                j += 1;
            }
        } else if b.get(i).is_some_and(|&c| ident(c)) {
            out.push((line_of(i), word_at(i).to_string()));
        }
    };
    // Inline modules open at each brace depth.
    let mut inline: Vec<(usize, String)> = Vec::new();
    let (mut depth, mut pending_mod): (usize, Option<String>) = (0, None);
    let mut i = 0;
    while i < b.len() {
        let c = b[i];
        if c == b'{' {
            depth += 1;
            if let Some(name) = pending_mod.take() {
                inline.push((depth, name));
            }
            i += 1;
            continue;
        }
        if c == b'}' {
            if inline.last().is_some_and(|(d, _)| *d == depth) {
                inline.pop();
            }
            depth = depth.saturating_sub(1);
            i += 1;
            continue;
        }
        if c == b';' {
            pending_mod = None;
        }
        if !ident(c) || (i > 0 && ident(b[i - 1])) {
            i += 1;
            continue;
        }
        let word = word_at(i);
        let next = i + word.len();
        if word == "mod" {
            let j = skip_ws(next);
            if b.get(j).is_some_and(|&c| ident(c)) {
                pending_mod = Some(word_at(j).to_string());
            }
        } else if word == "crate" && code[next..].starts_with("::") && !(i > 0 && b[i - 1] == b':') {
            after_root(next + 2, &mut out);
        } else if word == "super" && !(i > 0 && b[i - 1] == b':') {
            // Climb one level per `super`.
            let mut path: Vec<String> = module.to_vec();
            path.extend(inline.iter().map(|(_, n)| n.clone()));
            let mut j = i;
            while code[j..].starts_with("super") && code[j + 5..].starts_with("::") {
                path.pop();
                j = skip_ws(j + 7);
            }
            if j == i {
                // `pub(super)`, or `super` without a path.
                i = next;
                continue;
            }
            if path.is_empty() {
                after_root(j, &mut out);
            }
            i = j;
            continue;
        }
        i = next;
    }
    out
}

mod tests {
    use super::*;
    use std::path::{Path, PathBuf};

    fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                rust_files(&path, out);
            } else if path.extension().is_some_and(|e| e == "rs") {
                out.push(path);
            }
        }
    }

    /// The module path of a file under `src/` (`pool.rs`: `[pool]`; `model/conv/direct.rs`:
    /// `[model, conv, direct]`; a `mod.rs` is its folder's module).
    fn module_path(rel: &Path) -> Vec<String> {
        let mut parts: Vec<String> = rel.iter().map(|p| p.to_string_lossy().into_owned()).collect();
        let last = parts.pop().unwrap();
        if last != "mod.rs" {
            parts.push(last.trim_end_matches(".rs").to_string());
        }
        parts
    }

    /// Every violation of the layers in the files: `file:line: a -> b (...)`.
    fn violations(files: &[(String, String)]) -> Vec<String> {
        let rank = |m: &str| LAYERS.iter().position(|&l| l == m);
        let mut out = Vec::new();
        for (rel, source) in files {
            let rel_path = Path::new(rel);
            if OUTSIDE.contains(&rel.as_str()) {
                continue;
            }
            let module = module_path(rel_path);
            let top = &module[0];
            let Some(own) = rank(top) else {
                out.push(format!("src/{rel}: module `{top}` is not in layers::LAYERS; give it its place"));
                continue;
            };
            let code = code_only(source);
            for (line, name) in root_references(&code, &module) {
                if let Some(r) = rank(&name) {
                    if r > own {
                        out.push(format!(
                            "src/{rel}:{line}: `{top}` refers to `{name}`, a layer above it ({top} is layer {own}, {name} layer {r})"
                        ));
                    }
                }
            }
            for &(krate, owner) in ONLY {
                if top == owner {
                    continue;
                }
                let b = code.as_bytes();
                let mut from = 0;
                while let Some(p) = code[from..].find(krate) {
                    let at = from + p;
                    let end = at + krate.len();
                    let ident = |c: u8| c.is_ascii_alphanumeric() || c == b'_';
                    let whole = (at == 0 || !ident(b[at - 1]) && b[at - 1] != b':')
                        && b.get(end).is_none_or(|&c| !ident(c))
                        && code[end..].starts_with("::");
                    if whole {
                        let line = 1 + b[..at].iter().filter(|&&c| c == b'\n').count();
                        out.push(format!(
                            "src/{rel}:{line}: `{top}` names `{krate}`, which only `{owner}` may"
                        ));
                    }
                    from = end;
                }
            }
        }
        out
    }

    #[test]
    fn imports_point_down_the_layers() {
        let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let mut paths = Vec::new();
        rust_files(&src, &mut paths);
        paths.sort();
        let files: Vec<(String, String)> = paths
            .iter()
            .map(|p| {
                let rel = p.strip_prefix(&src).unwrap().to_string_lossy().replace('\\', "/");
                (rel, std::fs::read_to_string(p).unwrap())
            })
            .collect();
        assert!(files.len() > 50, "{} files under {}", files.len(), src.display());
        let v = violations(&files);
        assert!(
            v.is_empty(),
            "imports that run up the layers (ARCHITECTURE.md, \"Layers\"):\n{}",
            v.join("\n")
        );
    }

    #[test]
    fn every_layer_is_a_module() {
        let lib = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/lib.rs")).unwrap();
        for m in LAYERS {
            assert!(lib.contains(&format!("mod {m};")), "`{m}` is in LAYERS but not a module of lib.rs");
        }
    }

    /// The checker on tiny files: each case a file, its source and the violations expected.
    #[test]
    fn the_checker_finds_upward_references_and_only_those() {
        let check = |rel: &str, source: &str, want: &[&str]| {
            let got = violations(&[(rel.to_string(), source.to_string())]);
            assert_eq!(got.len(), want.len(), "{rel}: {source:?}: {got:#?}");
            for (g, w) in got.iter().zip(want) {
                assert!(g.starts_with(w), "{rel}: {source:?}: {g} is not {w}..");
            }
        };
        check("pool.rs", "use crate::labels::Attribute;\nuse crate::places;", &[]);
        check("pool.rs", "use crate::query::Region;", &["src/pool.rs:1: `pool` refers to `query`"]);
        check(
            "pool.rs",
            "fn f() {\n    crate::tagger::f()\n}",
            &["src/pool.rs:2: `pool` refers to `tagger`"],
        );
        check(
            "regions.rs",
            "use crate::{\n    geom,\n    labels::{self, Attribute},\n    pool::Column,\n};",
            &["src/regions.rs:4: `regions` refers to `pool`"],
        );
        check(
            "raster.rs",
            "use super::tagger::TaggedFrame;",
            &["src/raster.rs:1: `raster` refers to `tagger`"],
        );
        check(
            "model/conv/direct.rs",
            "use super::super::Layer;\nuse super::super::super::cli;",
            &["src/model/conv/direct.rs:2: `model` refers to `cli`"],
        );
        // Inside an inline module, `super` is the file's module.
        check(
            "pool.rs",
            "mod tests {\n    use super::*;\n    use super::super::cli;\n}",
            &["src/pool.rs:3: `pool` refers to `cli`"],
        );
        // Comments, doc comments and strings do not count; `$crate` does.
        check(
            "geom.rs",
            "// crate::cli\n/// [`crate::cli`]\n/* crate::cli /* nested */ crate::cli */\nconst S: &str = \"crate::cli\";\nconst R: &str = r#\"crate::cli \"x\"\"#;\nconst C: char = '\"'; fn f<'a>(x: &'a str) -> &'a str { x }",
            &[],
        );
        check(
            "log/mod.rs",
            "macro_rules! m { () => { $crate::cli::f() } }",
            &["src/log/mod.rs:1: `log` refers to `cli`"],
        );
        check(
            "tagger/learned.rs",
            "use candle_core::Tensor;",
            &["src/tagger/learned.rs:1: `tagger` names `candle_core`"],
        );
        check(
            "train/mod.rs",
            "fn f() -> candle_core::Result<()> { Ok(()) }",
            &["src/train/mod.rs:1: `train` names `candle_core`"],
        );
        check("model/ops.rs", "use candle_core::Tensor;", &[]);
        check("widgets.rs", "", &["src/widgets.rs: module `widgets` is not in layers::LAYERS"]);
    }
}
