//! The run folder as a whole: paths inside it are stored relative to it, so that a
//! folder copied or moved elsewhere is read from where it now is and nowhere else.

use std::path::{Component, Path, PathBuf};

/// `path` relative to the folder `base` (`.` for `base` itself, `..` for its parent),
/// lexically, after making both absolute against the working directory; `path` as it is
/// where it cannot be made absolute.
pub fn relative(path: &Path, base: &Path) -> PathBuf {
    let (Ok(path), Ok(base)) = (std::path::absolute(path), std::path::absolute(base)) else {
        return path.to_path_buf();
    };
    let (path, base) = (normalize(&path), normalize(&base));
    let p: Vec<Component> = path.components().collect();
    let b: Vec<Component> = base.components().collect();
    let common = p.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut out = PathBuf::new();
    for _ in common..b.len() {
        out.push("..");
    }
    for c in &p[common..] {
        out.push(c);
    }
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    out
}

/// `path` (as stored in a file of the folder `base`) where it is now: a relative path
/// joined to `base`, without `.` and `x/..` steps; an absolute one as it is.
pub fn resolve(path: &Path, base: &Path) -> PathBuf {
    if path.is_absolute() {
        return path.to_path_buf();
    }
    normalize(&base.join(path))
}

/// `path` without `.` components and with each `name/..` pair removed, lexically (a
/// leading `..` of a relative path is kept).
fn normalize(path: &Path) -> PathBuf {
    let mut out: Vec<Component> = Vec::new();
    for c in path.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => match out.last() {
                Some(Component::Normal(_)) => {
                    out.pop();
                }
                Some(Component::RootDir | Component::Prefix(_)) => {}
                _ => out.push(c),
            },
            c => out.push(c),
        }
    }
    if out.is_empty() {
        return PathBuf::from(".");
    }
    out.iter().collect()
}

/// A flag value that is a path under `base` (`--flag=PATH` or a bare `PATH`), rewritten
/// relative to `base`; any other argument as it is.
pub fn relative_arg(arg: &str, base: &Path) -> String {
    let (flag, value) = match arg.split_once('=') {
        Some((f, v)) if f.starts_with('-') => (Some(f), v),
        _ => (None, arg),
    };
    let under = |v: &str| -> Option<PathBuf> {
        if v.is_empty() || v.starts_with('-') {
            return None;
        }
        let abs = normalize(&std::path::absolute(v).ok()?);
        let b = normalize(&std::path::absolute(base).ok()?);
        abs.starts_with(&b).then(|| relative(&abs, &b))
    };
    match (flag, under(value)) {
        (Some(f), Some(p)) => format!("{f}={}", p.display()),
        (None, Some(p)) => p.display().to_string(),
        _ => arg.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_are_stored_relative_to_the_folder_and_found_where_it_now_is() {
        let p = |s: &str| PathBuf::from(s);
        assert_eq!(relative(&p("/a/run"), &p("/a/run")), p("."));
        assert_eq!(relative(&p("/a/run"), &p("/a/run/eval-1")), p(".."));
        assert_eq!(relative(&p("/a/run/eval-1"), &p("/a/run")), p("eval-1"));
        assert_eq!(relative(&p("/a/run/./x/../y"), &p("/a/run/")), p("y"));
        assert_eq!(relative(&p("/b/c"), &p("/a/run")), p("../../b/c"));
        assert_eq!(resolve(&p("."), &p("/moved/run")), p("/moved/run"));
        assert_eq!(resolve(&p(".."), &p("/moved/run/eval-1")), p("/moved/run"));
        assert_eq!(resolve(&p("eval-1"), &p("copy")), p("copy/eval-1"));
        assert_eq!(resolve(&p("/abs"), &p("copy")), p("/abs"));
        assert_eq!(resolve(&p(".."), &p("run")), p("."));
        assert_eq!(resolve(&p("../.."), &p("run")), p(".."));
    }

    #[test]
    fn only_arguments_naming_a_path_under_the_folder_are_rewritten() {
        let base = Path::new("/r/run/eval-1");
        assert_eq!(
            relative_arg("--record-messages=/r/run/eval-1", base),
            "--record-messages=."
        );
        assert_eq!(
            relative_arg("--record-frames=/r/run/eval-1/frames.jsonl", base),
            "--record-frames=frames.jsonl"
        );
        assert_eq!(relative_arg("/r/run/eval-1/x", base), "x");
        for same in [
            "--k=8",
            "--zenoh-config=/etc/z.json5",
            "--learning-rate=1e-3",
            "-v",
        ] {
            assert_eq!(relative_arg(same, base), same);
        }
    }
}
