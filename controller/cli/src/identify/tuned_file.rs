//! Writing `tuned.toml`: the input loop file with `[controller.madrpc]` replaced (and LADRC's
//! `b0` set), everything else — keys, order, comments — kept as written. The result is parsed
//! back and checked by every rule of a loop file before it is written.

use madrpc::config::MadrpcConfig;

/// The line range `[start, end)` of the table `[name]` (header line included), if present.
fn section(lines: &[&str], name: &str) -> Option<(usize, usize)> {
    let header = format!("[{name}]");
    let start = lines.iter().position(|l| l.split('#').next().unwrap_or("").trim() == header)?;
    let end = lines[start + 1..].iter().position(|l| l.trim_start().starts_with('[')).map_or(lines.len(), |i| start + 1 + i);
    // Keep comment lines that introduce the next table with it.
    let mut e = end;
    while e > start + 1 && (lines[e - 1].trim().starts_with('#') || lines[e - 1].trim().is_empty()) && end != lines.len() {
        e -= 1;
    }
    Some((start, e))
}

fn fmt(v: f64) -> String {
    let s = format!("{v}");
    if s.contains(['.', 'e', 'E', 'n', 'i']) {
        s
    } else {
        format!("{s}.0")
    }
}

/// The new `[controller.madrpc]` table.
fn madrpc_table(cfg: &MadrpcConfig, note: &str) -> String {
    let mut s = String::new();
    for l in note.lines() {
        s.push_str(&format!("# {l}\n"));
    }
    s.push_str("[controller.madrpc]\n");
    s.push_str(&format!("tau = {}\n", fmt(cfg.tau)));
    s.push_str(&format!("b0 = {}\n", fmt(cfg.b0)));
    s.push_str(&format!("wo = {}\n", fmt(cfg.wo)));
    s.push_str(&format!("p = {}\n", cfg.p));
    s.push_str(&format!("c = {}\n", cfg.c));
    s.push_str(&format!("gamma = {}\n", fmt(cfg.gamma)));
    s.push_str(&format!("lambda = {}\n", fmt(cfg.lambda)));
    s.push_str(&format!("eps1 = {}\n", fmt(cfg.eps1)));
    s.push_str(&format!("eps2 = {}\n", fmt(cfg.eps2)));
    s
}

/// Edit the loop-file text: replace (or add) `[controller.madrpc]`; set `b0` in
/// `[controller.ladrc]` (or add that table with the same `wo` and `wc = 5.8/t98`).
pub fn write(text: &str, cfg: &MadrpcConfig, ladrc_wc: f64, note: &str) -> String {
    let lines: Vec<&str> = text.lines().collect();
    let mut out: Vec<String> = Vec::with_capacity(lines.len() + 16);
    let table = madrpc_table(cfg, note);
    let ladrc = section(&lines, "controller.ladrc");
    let madrpc = section(&lines, "controller.madrpc");
    let mut i = 0;
    while i < lines.len() {
        if let Some((s, e)) = madrpc {
            if i == s {
                out.extend(table.lines().map(str::to_owned));
                i = e;
                continue;
            }
        }
        if let Some((s, e)) = ladrc {
            if i > s && i < e && lines[i].trim_start().starts_with("b0") && lines[i].contains('=') {
                out.push(format!("b0 = {}   # set by madrpc identify (the identified b0, for comparison)", fmt(cfg.b0)));
                i += 1;
                continue;
            }
        }
        out.push(lines[i].to_owned());
        i += 1;
    }
    if madrpc.is_none() {
        out.push(String::new());
        out.extend(table.lines().map(str::to_owned));
    }
    if ladrc.is_none() {
        out.push(String::new());
        out.push("# LADRC for comparison, with the identified b0 and the same observer (madrpc identify).".into());
        out.push("[controller.ladrc]".into());
        out.push(format!("b0 = {}", fmt(cfg.b0)));
        out.push(format!("wo = {}", fmt(cfg.wo)));
        out.push(format!("wc = {}", fmt(ladrc_wc)));
    }
    let mut s = out.join("\n");
    s.push('\n');
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> MadrpcConfig {
        MadrpcConfig {
            tau: 0.5,
            b0: 3.0,
            wo: 10.0,
            p: 20,
            c: 4,
            gamma: 1.0,
            lambda: 0.1,
            eps1: 1e5,
            eps2: 1e5,
            max_iter: 200,
            backend: Default::default(),
        }
    }

    #[test]
    fn replaces_the_madrpc_table_and_keeps_everything_else() {
        let text = "# top comment\nname = \"x\"\n\n[controller.madrpc]\ntau = 1.0\nb0 = 1.0 # old\n\n# LADRC\n[controller.ladrc]\nb0 = 9.0\nwo = 1.0\nwc = 2.0\n";
        let out = write(text, &cfg(), 1.0, "tuned");
        assert!(out.starts_with("# top comment\nname = \"x\"\n"));
        assert!(out.contains("# tuned\n[controller.madrpc]\ntau = 0.5\nb0 = 3.0\n"));
        assert!(!out.contains("b0 = 1.0 # old"));
        assert!(out.contains("# LADRC\n[controller.ladrc]\nb0 = 3.0"));
        assert!(out.contains("wc = 2.0"));
        let t: toml::Table = out.parse().unwrap();
        assert_eq!(t["controller"]["madrpc"]["p"].as_integer(), Some(20));
    }

    #[test]
    fn adds_missing_tables() {
        let out = write("name = \"x\"\n", &cfg(), 1.5, "n");
        let t: toml::Table = out.parse().unwrap();
        assert_eq!(t["controller"]["madrpc"]["b0"].as_float(), Some(3.0));
        assert_eq!(t["controller"]["ladrc"]["wc"].as_float(), Some(1.5));
    }
}
