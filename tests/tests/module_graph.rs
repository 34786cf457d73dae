//! The library's module graph, read from the source with `syn` (every path that names a
//! module of the crate: `use` declarations and paths written inline, `crate::`, `super::`
//! and `self::` alike, outside `#[cfg(test)]` modules):
//! - no two modules import each other, directly or round a circle, neither between the
//!   stages of `shared` nor between the files of one stage or of a front end;
//! - data flows one way: a stage imports only stages of its own layer or below
//!   ([`LAYERS`]), so geometry never imports an estimator and a stage never a pipeline.
//!
//! cargo-cycles 0.2.0 (crates.io) was tried first: it reads `use crate::` declarations
//! only, and missed the circle `profile` -> `localization::config` -> `profile`, written
//! as an inline path; cargo-modules needs rust-analyzer's crates built, minutes of CI.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use syn::visit::Visit;

/// The stages of `shared`, from the bottom of the flow to its top: a module may import
/// modules of its own layer (no circles) and of the layers below, never above.
const LAYERS: &[&[&str]] = &[
    // Plain types and geometry.
    &["error", "blob", "files", "geometry"],
    &["camera", "image", "georeference"],
    // Estimators are pure functions on geometry; the ONNX runtime and COLMAP's process
    // are the edges the stages run through.
    &["estimators", "model_runtime", "colmap"],
    // The stages that turn images into data.
    &["features", "semantics", "depth", "sfm"],
    // Matching, and retrieval, whose VLAD assigns descriptors by it.
    &["matching", "retrieval", "plan"],
    // What stores the stages' outputs and judges them (the networks' calibration is
    // measured over a map's tracks).
    &["bundle", "network_cache", "network_calibration", "evaluation", "viz"],
    // The two pipelines.
    &["mapping", "localization"],
    // What is made of the pipelines' settings.
    &["profile", "cli"],
];

/// The module path of each source file under `src` (`a/b.rs` and `a/b/mod.rs` are `a::b`;
/// `lib.rs` and `main.rs` the root, the empty path).
fn modules(src: &Path) -> BTreeMap<Vec<String>, PathBuf> {
    fn walk(dir: &Path, prefix: &[String], out: &mut BTreeMap<Vec<String>, PathBuf>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
        entries.sort();
        for path in entries {
            let name = path.file_stem().unwrap().to_string_lossy().to_string();
            if path.is_dir() {
                let mut p = prefix.to_vec();
                p.push(name);
                walk(&path, &p, out);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let module = match name.as_str() {
                    "mod" => prefix.to_vec(),
                    "lib" | "main" if prefix.is_empty() => vec![],
                    _ if prefix.first().is_some_and(|p| p == "bin") => continue,
                    _ => [prefix, &[name]].concat(),
                };
                out.insert(module, path);
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(src, &[], &mut out);
    out
}

/// Every crate-internal path of one file, resolved to an absolute module path (the longest
/// prefix that is a module).
struct PathCollector<'a> {
    /// The module of the file and of the inline modules around the visitor.
    scope: Vec<String>,
    known: &'a BTreeSet<Vec<String>>,
    found: BTreeSet<Vec<String>>,
}

impl PathCollector<'_> {
    fn resolve(&mut self, segments: &[String]) {
        let mut absolute: Vec<String> = match segments.first().map(String::as_str) {
            Some("crate") => vec![],
            Some("super") | Some("self") => self.scope.clone(),
            _ => return,
        };
        let mut rest = segments;
        if rest[0] == "crate" || rest[0] == "self" {
            rest = &rest[1..];
        }
        while rest.first().is_some_and(|s| s == "super") {
            absolute.pop();
            rest = &rest[1..];
        }
        absolute.extend(rest.iter().cloned());
        let target = (0..=absolute.len()).rev().map(|n| absolute[..n].to_vec()).find(|p| self.known.contains(p)).unwrap_or_default();
        self.found.insert(target);
    }

    fn use_tree(&mut self, prefix: &mut Vec<String>, tree: &syn::UseTree) {
        match tree {
            syn::UseTree::Path(p) => {
                prefix.push(p.ident.to_string());
                self.use_tree(prefix, &p.tree);
                prefix.pop();
            }
            syn::UseTree::Name(n) => {
                prefix.push(n.ident.to_string());
                self.resolve(&prefix.clone());
                prefix.pop();
            }
            syn::UseTree::Rename(r) => {
                prefix.push(r.ident.to_string());
                self.resolve(&prefix.clone());
                prefix.pop();
            }
            syn::UseTree::Glob(_) => self.resolve(&prefix.clone()),
            syn::UseTree::Group(g) => g.items.iter().for_each(|t| self.use_tree(prefix, t)),
        }
    }
}

fn is_cfg_test(attrs: &[syn::Attribute]) -> bool {
    attrs.iter().any(|a| a.path().is_ident("cfg") && a.meta.require_list().is_ok_and(|l| l.tokens.to_string().contains("test")))
}

impl<'ast> Visit<'ast> for PathCollector<'_> {
    fn visit_item_use(&mut self, item: &'ast syn::ItemUse) {
        self.use_tree(&mut vec![], &item.tree);
    }

    fn visit_path(&mut self, path: &'ast syn::Path) {
        let segments: Vec<String> = path.segments.iter().map(|s| s.ident.to_string()).collect();
        self.resolve(&segments);
        syn::visit::visit_path(self, path);
    }

    fn visit_item_mod(&mut self, item: &'ast syn::ItemMod) {
        if is_cfg_test(&item.attrs) || item.content.is_none() {
            return;
        }
        self.scope.push(item.ident.to_string());
        syn::visit::visit_item_mod(self, item);
        self.scope.pop();
    }

    fn visit_item_fn(&mut self, item: &'ast syn::ItemFn) {
        if !is_cfg_test(&item.attrs) {
            syn::visit::visit_item_fn(self, item);
        }
    }
}

/// Module -> the modules it names, for one crate's `src`.
fn imports(src: &Path) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    let files = modules(src);
    let known: BTreeSet<Vec<String>> = files.keys().cloned().collect();
    files
        .iter()
        .map(|(module, path)| {
            let text = std::fs::read_to_string(path).unwrap();
            let file = syn::parse_file(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let mut collector = PathCollector { scope: module.clone(), known: &known, found: BTreeSet::new() };
            collector.visit_file(&file);
            let found = collector.found.into_iter().filter(|t| t != module && !t.is_empty()).collect();
            (module.clone(), found)
        })
        .collect()
}

/// A circle in `graph`, if there is one (depth-first search).
fn find_cycle<N: Ord + Clone>(graph: &BTreeMap<N, BTreeSet<N>>) -> Option<Vec<N>> {
    fn visit<N: Ord + Clone>(n: &N, graph: &BTreeMap<N, BTreeSet<N>>, state: &mut BTreeMap<N, bool>, stack: &mut Vec<N>) -> Option<Vec<N>> {
        match state.get(n) {
            Some(true) => return None,
            Some(false) => {
                let start = stack.iter().position(|m| m == n).unwrap();
                return Some([&stack[start..], std::slice::from_ref(n)].concat());
            }
            None => {}
        }
        state.insert(n.clone(), false);
        stack.push(n.clone());
        for m in graph.get(n).into_iter().flatten() {
            if let Some(cycle) = visit(m, graph, state, stack) {
                return Some(cycle);
            }
        }
        stack.pop();
        state.insert(n.clone(), true);
        None
    }
    let mut state = BTreeMap::new();
    graph.keys().find_map(|n| visit(n, graph, &mut state, &mut vec![]))
}

fn shown(path: &[String]) -> String {
    path.join("::")
}

/// The graph between the files of each module that has several: edges between modules
/// that are neither above nor below one another (a `mod.rs` that re-exports its files and
/// a file that uses its parent's types is ownership, not a circle).
fn sibling_graph(imports: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    let related = |a: &[String], b: &[String]| a.starts_with(b) || b.starts_with(a);
    imports
        .iter()
        .map(|(a, targets)| (a.clone(), targets.iter().filter(|b| a.first() == b.first() && !related(a, b)).cloned().collect()))
        .collect()
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn the_library_stages_import_down_the_flow_and_never_round_a_circle() {
    let imports = imports(&workspace().join("shared/src"));
    let layer_of: BTreeMap<&str, usize> = LAYERS.iter().enumerate().flat_map(|(i, names)| names.iter().map(move |n| (*n, i))).collect();
    let mut stages: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut against_the_flow = Vec::new();
    for (module, targets) in &imports {
        let Some(stage) = module.first() else { continue };
        assert!(layer_of.contains_key(stage.as_str()), "shared::{stage} is in no layer of LAYERS in {}: say where it sits in the flow", file!());
        for target in targets.iter().filter(|t| t.first() != Some(stage)) {
            let to = &target[0];
            stages.entry(stage.clone()).or_default().insert(to.clone());
            if layer_of.get(to.as_str()).is_some_and(|&l| l > layer_of[stage.as_str()]) {
                against_the_flow.push(format!("shared::{} imports shared::{} (layer {} above {})", shown(module), shown(target), layer_of[to.as_str()], layer_of[stage.as_str()]));
            }
        }
    }
    assert!(against_the_flow.is_empty(), "imports against the flow:\n{}", against_the_flow.join("\n"));
    if let Some(cycle) = find_cycle(&stages) {
        panic!("the stages import round a circle: {}", cycle.join(" -> "));
    }
    if let Some(cycle) = find_cycle(&sibling_graph(&imports)) {
        panic!("files of one stage import round a circle: {}", cycle.iter().map(|m| shown(m)).collect::<Vec<_>>().join(" -> "));
    }
    // The check sees what it is for: the edges every reader of the code knows are there.
    for (from, to) in [("localization", "estimators"), ("matching", "features"), ("profile", "localization"), ("mapping", "bundle")] {
        assert!(stages.get(from).is_some_and(|t| t.contains(to)), "shared::{from} -> shared::{to} not seen: {stages:?}");
    }
}

#[test]
fn the_front_ends_files_never_import_round_a_circle() {
    for front_end in ["mapper", "localizer"] {
        let imports = imports(&workspace().join(front_end).join("src"));
        assert!(imports.len() > 3, "{front_end}: {imports:?}");
        let files: BTreeMap<Vec<String>, BTreeSet<Vec<String>>> = imports.iter().map(|(m, t)| (m.clone(), t.iter().filter(|t| !t.is_empty() && !m.is_empty()).cloned().collect())).collect();
        if let Some(cycle) = find_cycle(&files) {
            panic!("{front_end}'s files import round a circle: {}", cycle.iter().map(|m| shown(m)).collect::<Vec<_>>().join(" -> "));
        }
    }
}

/// The longest a front end's function may be: the front ends parse arguments, draw
/// progress and print reports; a longer function is a pipeline that belongs in `shared`.
const FRONT_END_MAX_FUNCTION_LINES: usize = 80;

/// Each function of the file `source` (free, or in an impl or trait) and its lines.
fn function_lengths(source: &str) -> Vec<(String, usize)> {
    struct Lengths(Vec<(String, usize)>);
    impl Lengths {
        fn add(&mut self, name: &syn::Ident, span: proc_macro2::Span) {
            self.0.push((name.to_string(), span.end().line + 1 - span.start().line));
        }
    }
    impl<'a> Visit<'a> for Lengths {
        fn visit_item_fn(&mut self, f: &'a syn::ItemFn) {
            self.add(&f.sig.ident, syn::spanned::Spanned::span(f));
            syn::visit::visit_item_fn(self, f);
        }
        fn visit_impl_item_fn(&mut self, f: &'a syn::ImplItemFn) {
            self.add(&f.sig.ident, syn::spanned::Spanned::span(f));
            syn::visit::visit_impl_item_fn(self, f);
        }
    }
    let mut lengths = Lengths(Vec::new());
    lengths.visit_file(&syn::parse_file(source).expect("the source parses"));
    lengths.0
}

#[test]
fn the_front_ends_functions_are_short() {
    let mut long = Vec::new();
    for front_end in ["mapper", "localizer"] {
        let modules = modules(&workspace().join(front_end).join("src"));
        assert!(modules.len() > 3, "{front_end}: {modules:?}");
        for path in modules.values() {
            for (name, lines) in function_lengths(&std::fs::read_to_string(path).unwrap()) {
                if lines > FRONT_END_MAX_FUNCTION_LINES {
                    long.push(format!("{}: {name} ({lines} lines)", path.display()));
                }
            }
        }
    }
    assert!(long.is_empty(), "front-end functions over {FRONT_END_MAX_FUNCTION_LINES} lines (move the pipeline into shared): {long:?}");
    // The measure itself: a function of 3 lines, one of 4 in an impl.
    let measured = function_lengths("fn a() {\n    1;\n}\nstruct S;\nimpl S {\n    fn b() {\n        1;\n        2;\n    }\n}\n");
    assert_eq!(measured, [("a".to_string(), 3), ("b".to_string(), 4)]);
}

#[test]
fn a_circle_and_an_import_against_the_flow_are_found() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path();
    std::fs::create_dir_all(src.join("stage")).unwrap();
    std::fs::write(src.join("lib.rs"), "pub mod stage; pub mod geometry;").unwrap();
    std::fs::write(src.join("stage/mod.rs"), "mod a; mod b; pub use a::A;").unwrap();
    std::fs::write(src.join("stage/a.rs"), "use super::b::B; pub struct A;").unwrap();
    // b names a inline, in a function body: no `use` line for it.
    std::fs::write(src.join("stage/b.rs"), "pub struct B; fn f() { let _ = crate::stage::a::A; }").unwrap();
    std::fs::write(src.join("geometry.rs"), "fn g() -> Option<crate::stage::A> { None }").unwrap();
    let imports = imports(src);
    let cycle = find_cycle(&sibling_graph(&imports)).expect("a -> b -> a");
    assert_eq!(cycle.len(), 3, "{cycle:?}");
    assert!(imports[&vec!["geometry".to_string()]].contains(&vec!["stage".to_string()]), "{imports:?}");
}
