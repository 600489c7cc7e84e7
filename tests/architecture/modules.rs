//! The modules of one crate target and which of them each one names, read from the source:
//! `mod` declarations find the modules (from the target's root file), and every path that
//! starts with `crate::`, `super::` or `self::` (in `use` lines and in code alike, groups
//! such as `crate::{a::X, b}` expanded), and every bare `child::` a module says of its own
//! child modules, is an edge to the module the path lands in. Re-exports are followed: the
//! root's `pub use node::Bus` is the crate's face, so `crate::Bus` is an edge to `node`, not
//! to the root, and the root's own `pub use` lines are not edges. Comments, string literals
//! and what follows a file's first top-level `#[cfg(test)]` (its tests) are left out.
//!
//! A lexical reading, not the compiler's: a path through a `use` alias of a module is not
//! followed (this workspace names modules by their paths), and a local item that shadows a
//! child module's name would count as naming it.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};

/// A module by its path from the crate root (`[]` is the root).
pub type ModulePath = Vec<String>;

/// One crate target's modules and the edges between them.
#[derive(Debug, Default)]
pub struct ModuleGraph {
    pub files: BTreeMap<ModulePath, PathBuf>,
    pub edges: BTreeSet<(ModulePath, ModulePath)>,
}

#[derive(Debug, Clone, PartialEq)]
enum Token {
    Ident(String),
    PathSep,
    Open,
    Close,
    Comma,
    Semi,
    Other,
}

/// The file's code: cut at its tests, without comments, string or character literals (their
/// line breaks kept, so lines are where they were).
pub fn code_of(text: &str) -> String {
    let mut kept = String::new();
    for line in text.lines() {
        if line.starts_with("#[cfg(test)]") {
            break;
        }
        kept.push_str(line);
        kept.push('\n');
    }
    let chars: Vec<char> = kept.chars().collect();
    let mut out = String::with_capacity(chars.len());
    let mut i = 0;
    while i < chars.len() {
        match chars[i] {
            '/' if chars.get(i + 1) == Some(&'/') => {
                while i < chars.len() && chars[i] != '\n' {
                    i += 1;
                }
            }
            '/' if chars.get(i + 1) == Some(&'*') => {
                i += 2;
                while i + 1 < chars.len() && !(chars[i] == '*' && chars[i + 1] == '/') {
                    if chars[i] == '\n' {
                        out.push('\n');
                    }
                    i += 1;
                }
                i += 2;
            }
            'r' if chars.get(i + 1) == Some(&'#') || chars.get(i + 1) == Some(&'"') => {
                // A raw string r"…" or r#"…"#, or an identifier starting with r.
                let hashes = chars[i + 1..].iter().take_while(|c| **c == '#').count();
                if chars.get(i + 1 + hashes) == Some(&'"')
                    && (i == 0 || !(chars[i - 1].is_alphanumeric() || chars[i - 1] == '_'))
                {
                    i += 2 + hashes;
                    let end: String = std::iter::once('"')
                        .chain(std::iter::repeat_n('#', hashes))
                        .collect();
                    while i < chars.len()
                        && !chars[i..].starts_with(&end.chars().collect::<Vec<_>>())
                    {
                        if chars[i] == '\n' {
                            out.push('\n');
                        }
                        i += 1;
                    }
                    i += end.len();
                    out.push_str("\"\"");
                } else {
                    out.push('r');
                    i += 1;
                }
            }
            '"' => {
                i += 1;
                while i < chars.len() && chars[i] != '"' {
                    // A line break, or an escaped one (a string continued on the next line).
                    if chars[i] == '\n' || (chars[i] == '\\' && chars.get(i + 1) == Some(&'\n')) {
                        out.push('\n');
                    }
                    i += if chars[i] == '\\' { 2 } else { 1 };
                }
                i += 1;
                out.push_str("\"\"");
            }
            '\'' => {
                // A character literal ('x', '\n', '\u{7f}'); a lifetime ('a) is left as it is.
                if chars.get(i + 1) == Some(&'\\') {
                    i += 2;
                    while i < chars.len() && chars[i] != '\'' {
                        i += 1;
                    }
                    i += 1;
                } else if chars.get(i + 2) == Some(&'\'') {
                    i += 3;
                } else {
                    i += 1;
                }
                out.push(' ');
            }
            c => {
                out.push(c);
                i += 1;
            }
        }
    }
    out
}

fn tokens(code: &str) -> Vec<Token> {
    let chars: Vec<char> = code.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        if c.is_alphabetic() || c == '_' {
            let start = i;
            while i < chars.len() && (chars[i].is_alphanumeric() || chars[i] == '_') {
                i += 1;
            }
            out.push(Token::Ident(chars[start..i].iter().collect()));
            continue;
        }
        out.push(match c {
            ':' if chars.get(i + 1) == Some(&':') => {
                i += 1;
                Token::PathSep
            }
            '{' => Token::Open,
            '}' => Token::Close,
            ',' => Token::Comma,
            ';' => Token::Semi,
            c if c.is_whitespace() => {
                i += 1;
                continue;
            }
            _ => Token::Other,
        });
        i += 1;
    }
    out
}

/// The paths of the tree starting at `tokens[i]` (after a `::`), each `prefix` + its
/// segments; returns where the tree ends. `a::{b::C, d as e}` gives `a::b::C` and `a::d`.
fn path_tree(
    tokens: &[Token],
    mut i: usize,
    mut prefix: ModulePath,
    out: &mut Vec<ModulePath>,
) -> usize {
    loop {
        match tokens.get(i) {
            Some(Token::Ident(name)) => {
                prefix.push(name.clone());
                i += 1;
                if tokens.get(i) != Some(&Token::PathSep) {
                    out.push(prefix);
                    return i;
                }
                i += 1;
            }
            Some(Token::Open) => {
                i += 1;
                loop {
                    i = path_tree(tokens, i, prefix.clone(), out);
                    // Skip an alias (`as e`) up to the item's end.
                    while !matches!(tokens.get(i), Some(Token::Comma | Token::Close) | None) {
                        i += 1;
                    }
                    match tokens.get(i) {
                        Some(Token::Comma) => i += 1,
                        Some(Token::Close) => {
                            return i + 1;
                        }
                        _ => return i,
                    }
                    if tokens.get(i) == Some(&Token::Close) {
                        return i + 1; // a trailing comma
                    }
                }
            }
            _ => {
                out.push(prefix);
                return i;
            }
        }
    }
}

/// `segments` read from module `here` (`super`, `self` applied).
fn absolute(here: &[String], base: &str, segments: &[String]) -> ModulePath {
    let mut path: ModulePath = match base {
        "crate" => Vec::new(),
        _ => here.to_vec(),
    };
    let segments = if base == "super" {
        path.pop();
        segments
    } else {
        segments
    };
    for s in segments {
        match s.as_str() {
            "super" => {
                path.pop();
            }
            "self" => {}
            _ => path.push(s.clone()),
        }
    }
    path
}

/// The names of the `mod name;` declarations in `tokens` (not inline `mod name { … }`).
fn declared_modules(tokens: &[Token]) -> Vec<String> {
    tokens
        .windows(3)
        .filter_map(|w| match w {
            [Token::Ident(m), Token::Ident(name), Token::Semi] if m == "mod" => Some(name.clone()),
            _ => None,
        })
        .collect()
}

/// The `pub use` statements' spans in `tokens`, and where each starts.
fn pub_use_spans(tokens: &[Token]) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut i = 0;
    while i + 1 < tokens.len() {
        if tokens[i] == Token::Ident("pub".into()) && tokens[i + 1] == Token::Ident("use".into()) {
            let start = i;
            while i < tokens.len() && tokens[i] != Token::Semi {
                i += 1;
            }
            spans.push((start, i));
        }
        i += 1;
    }
    spans
}

/// The module `path` lands in, and what of it is left over (an item's name, a method).
fn landing<'a>(
    files: &BTreeMap<ModulePath, PathBuf>,
    path: &'a [String],
) -> (ModulePath, &'a [String]) {
    let n = (0..=path.len())
        .rev()
        .find(|n| files.contains_key(&path[..*n]))
        .unwrap_or(0);
    (path[..n].to_vec(), &path[n..])
}

impl ModuleGraph {
    /// The graph of the target whose root file is `root`.
    #[allow(
        clippy::too_many_lines,
        reason = "one pass over the tokens of a target's modules, read top to bottom"
    )]
    pub fn read(root: &Path) -> Self {
        let mut graph = ModuleGraph::default();
        let mut code: BTreeMap<ModulePath, Vec<Token>> = BTreeMap::new();
        let mut queue: VecDeque<(ModulePath, PathBuf)> = [(Vec::new(), root.to_owned())].into();
        while let Some((module, file)) = queue.pop_front() {
            let text = std::fs::read_to_string(&file)
                .unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            let t = tokens(&code_of(&text));
            let dir = match file.file_name().and_then(|n| n.to_str()) {
                Some("lib.rs" | "main.rs" | "mod.rs") => file.parent().unwrap().to_owned(),
                _ => file.with_extension(""),
            };
            for child in declared_modules(&t) {
                let flat = dir.join(format!("{child}.rs"));
                let nested = dir.join(&child).join("mod.rs");
                let path = if flat.exists() { flat } else { nested };
                let mut m = module.clone();
                m.push(child);
                if path.exists() {
                    queue.push_back((m, path));
                }
            }
            graph.files.insert(module.clone(), file);
            code.insert(module, t);
        }
        // What each module re-exports: (module, name) → the module it comes from, or None for
        // another crate's item.
        let mut reexports: BTreeMap<(ModulePath, String), Option<ModulePath>> = BTreeMap::new();
        for (module, t) in &code {
            for (start, end) in pub_use_spans(t) {
                let mut paths = Vec::new();
                let span = &t[start + 2..=end.min(t.len() - 1)];
                path_tree(span, 0, Vec::new(), &mut paths);
                for p in paths {
                    let Some(name) = p.last() else { continue };
                    let (from, internal) = match p.first().map(String::as_str) {
                        Some(base @ ("crate" | "self" | "super")) => {
                            (absolute(module, base, &p[1..p.len() - 1]), true)
                        }
                        Some(first)
                            if graph
                                .files
                                .contains_key(&[module.clone(), vec![first.into()]].concat()) =>
                        {
                            (absolute(module, "self", &p[..p.len() - 1]), true)
                        }
                        _ => (Vec::new(), false),
                    };
                    let target = internal.then(|| landing(&graph.files, &from).0);
                    reexports.insert((module.clone(), name.clone()), target);
                }
            }
        }
        for (module, t) in &code {
            let children: BTreeSet<&str> = graph
                .files
                .keys()
                .filter(|k| k.len() == module.len() + 1 && k.starts_with(module))
                .map(|k| k.last().unwrap().as_str())
                .collect();
            let skipped: Vec<(usize, usize)> = if module.is_empty() {
                pub_use_spans(t)
            } else {
                Vec::new()
            };
            let mut i = 0;
            while i < t.len() {
                if let Some((_, end)) = skipped.iter().find(|(s, _)| *s == i) {
                    i = end + 1;
                    continue;
                }
                let after_sep = i > 0 && t[i - 1] == Token::PathSep;
                let mut paths = Vec::new();
                match &t[i] {
                    Token::Ident(base)
                        if !after_sep
                            && matches!(base.as_str(), "crate" | "super" | "self")
                            && t.get(i + 1) == Some(&Token::PathSep) =>
                    {
                        let mut relative = Vec::new();
                        let end = path_tree(t, i + 2, Vec::new(), &mut relative);
                        paths.extend(relative.iter().map(|r| absolute(module, base, r)));
                        i = end;
                    }
                    Token::Ident(name)
                        if !after_sep
                            && children.contains(name.as_str())
                            && t.get(i + 1) == Some(&Token::PathSep) =>
                    {
                        let mut relative = Vec::new();
                        let end = path_tree(t, i, Vec::new(), &mut relative);
                        paths.extend(relative.iter().map(|r| absolute(module, "self", r)));
                        i = end;
                    }
                    _ => i += 1,
                }
                for path in paths {
                    let (mut target, rest) = landing(&graph.files, &path);
                    if let Some(name) = rest.first() {
                        match reexports.get(&(target.clone(), name.clone())) {
                            Some(Some(from)) => target = from.clone(),
                            Some(None) => continue, // another crate's item, re-exported
                            None => {}
                        }
                    }
                    if &target != module {
                        graph.edges.insert((module.clone(), target));
                    }
                }
            }
        }
        graph
    }

    /// Every circle, each as the modules around it (the first repeated at the end), one per
    /// group of modules that reach one another.
    pub fn circles(&self) -> Vec<Vec<ModulePath>> {
        let next = |from: &ModulePath| -> Vec<ModulePath> {
            self.edges
                .iter()
                .filter(|(a, _)| a == from)
                .map(|(_, b)| b.clone())
                .collect()
        };
        let mut seen_groups: BTreeSet<BTreeSet<ModulePath>> = BTreeSet::new();
        let mut circles = Vec::new();
        for (a, b) in &self.edges {
            // The shortest way back from b to a, if there is one.
            let mut before: BTreeMap<ModulePath, ModulePath> = BTreeMap::new();
            let mut queue: VecDeque<ModulePath> = [b.clone()].into();
            let mut found = b == a;
            while let Some(m) = queue.pop_front() {
                if &m == a {
                    found = true;
                    break;
                }
                for n in next(&m) {
                    if n != *b && !before.contains_key(&n) {
                        before.insert(n.clone(), m.clone());
                        queue.push_back(n);
                    }
                }
            }
            if !found {
                continue;
            }
            let mut way = vec![a.clone()];
            let mut m = a.clone();
            while &m != b {
                m = before[&m].clone();
                way.push(m.clone());
            }
            way.reverse(); // b … a
            let mut circle = vec![a.clone()];
            circle.extend(way);
            let group: BTreeSet<ModulePath> = circle.iter().cloned().collect();
            if seen_groups.insert(group) {
                circles.push(circle);
            }
        }
        circles
    }
}

/// A module's name as a person writes it (`crate` for the root).
pub fn display(module: &ModulePath) -> String {
    if module.is_empty() {
        "crate".into()
    } else {
        module.join("::")
    }
}

#[cfg(test)]
mod reading {
    use super::*;

    fn paths(text: &str) -> Vec<ModulePath> {
        let t = tokens(&code_of(text));
        let mut out = Vec::new();
        path_tree(&t, 0, Vec::new(), &mut out);
        out
    }

    #[test]
    fn groups_aliases_and_comments_are_read_as_rust_reads_them() {
        assert_eq!(
            paths("{a::{b::C, d as e}, f,}"),
            vec![
                vec!["a".to_string(), "b".into(), "C".into()],
                vec!["a".into(), "d".into()],
                vec!["f".into()],
            ]
        );
        let code = code_of("x // crate::a\n\"crate::b\" '{' /* crate::c */ y\n#[cfg(test)]\nz");
        assert!(!code.contains("crate") && !code.contains('{'), "{code}");
        assert!(code.contains('x') && code.contains('y') && !code.contains('z'));
        let here = vec!["a".to_string(), "b".into()];
        assert_eq!(
            absolute(&here, "super", &["c".into()]),
            vec!["a".to_string(), "c".into()]
        );
        assert_eq!(
            absolute(&here, "crate", &["c".into()]),
            vec!["c".to_string()]
        );
    }
}
