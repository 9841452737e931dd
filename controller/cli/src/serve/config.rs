//! The service file of `madrpc serve`: a `[service]` table and one `[[loops]]` table per hosted
//! loop. Every rule is checked before any loop starts, and a refusal names the key (`loops[2].out`),
//! the value and the rule. The file crosses a process boundary, so it is bounded before it is
//! parsed: its size ([`MAX_SERVICE_FILE_BYTES`]), the number of loops ([`MAX_LOOPS`]) and the memory
//! all loops together may hold (`max_memory`, checked on the loop files' own estimates).

use crate::runtime::session::LoopSettings;
use madrpc::ControllerKind;
use serde::Deserialize;
use shared_types::{LoopName, Mode, WaitStrategy};
use std::path::{Component, Path, PathBuf};
use std::time::Duration;

/// Largest service file read (bytes).
pub const MAX_SERVICE_FILE_BYTES: u64 = 1 << 20;
/// Most loops one service hosts (each is one controller thread and, spawned, one plant process).
pub const MAX_LOOPS: usize = 64;

/// Why a service file was refused.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("service file {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("service file {path}: {size} bytes, above the limit of {MAX_SERVICE_FILE_BYTES} bytes")]
    TooLarge { path: String, size: u64 },
    #[error("service file {path}: {message}")]
    Parse { path: String, message: String },
    #[error("service file {path}: `{field}` = {value}: {rule}")]
    Invalid { path: String, field: String, value: String, rule: String },
    #[error("service file {path}: loop `{loop_name}` ({field}): {source}")]
    LoopFile { path: String, loop_name: String, field: String, source: Box<shared_types::ScenarioError> },
}

/// How loop threads and their plant children are placed on the CPUs (docs/method.md is silent;
/// the README's "Many loops in one service" states the rule).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placement {
    /// Loop `i`'s controller thread on CPU `i mod n`, its plant child on CPU `(i + 1) mod n`
    /// (`n` = CPUs available to the service); a loop's own `cpu` / `plant_cpu` win.
    RoundRobin,
    /// No pinning: the kernel places every thread and process.
    None,
}

impl Placement {
    pub fn as_str(self) -> &'static str {
        match self {
            Placement::RoundRobin => "round_robin",
            Placement::None => "none",
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    #[serde(default)]
    service: RawService,
    #[serde(default)]
    loops: Vec<RawLoop>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawService {
    out: Option<String>,
    placement: Option<String>,
    fifo: Option<i64>,
    mlock: Option<bool>,
    max_memory: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLoop {
    name: Option<String>,
    scenario: Option<String>,
    plant: Option<String>,
    controller: Option<String>,
    mode: Option<String>,
    ts_wall: Option<String>,
    wait: Option<String>,
    out: Option<String>,
    connect_timeout: Option<String>,
    restart_plant: Option<i64>,
    watchdog_misses: Option<i64>,
    qp_budget: Option<f64>,
    lost_after: Option<i64>,
    y_plausible: Option<f64>,
    cpu: Option<i64>,
    plant_cpu: Option<i64>,
}

/// One hosted loop, checked.
#[derive(Debug, Clone)]
pub struct LoopSpec {
    pub name: LoopName,
    /// A built-in name, or the loop file's path resolved against the service file's folder.
    pub scenario_arg: String,
    pub external_plant: bool,
    pub controller: ControllerKind,
    pub mode: Mode,
    pub ts_wall: Option<Duration>,
    pub wait: WaitStrategy,
    /// Relative to the service's output folder (default: the loop's name).
    pub out: PathBuf,
    pub connect_timeout: Duration,
    pub restart_plant: u32,
    pub watchdog_misses: Option<u32>,
    pub settings: LoopSettings,
    pub cpu: Option<usize>,
    pub plant_cpu: Option<usize>,
}

/// A checked service file.
#[derive(Debug, Clone)]
pub struct ServiceSpec {
    /// Where the file was read from (for messages and the summary).
    pub path: String,
    /// `[service] out`, resolved against the service file's folder.
    pub out: Option<PathBuf>,
    pub placement: Placement,
    pub fifo: Option<i32>,
    pub mlock: bool,
    pub max_memory: u64,
    pub loops: Vec<LoopSpec>,
}

/// Read and check a service file.
pub fn load(path: &Path) -> Result<ServiceSpec, ServiceError> {
    let shown = path.display().to_string();
    let read = |e| ServiceError::Read { path: shown.clone(), source: e };
    let size = std::fs::metadata(path).map_err(read)?.len();
    if size > MAX_SERVICE_FILE_BYTES {
        return Err(ServiceError::TooLarge { path: shown, size });
    }
    let bytes = std::fs::read(path).map_err(read)?;
    if bytes.len() as u64 > MAX_SERVICE_FILE_BYTES {
        return Err(ServiceError::TooLarge { path: shown, size: bytes.len() as u64 });
    }
    let text = String::from_utf8(bytes).map_err(|e| ServiceError::Parse { path: shown.clone(), message: format!("not UTF-8 ({e})") })?;
    let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
    parse(&text, &shown, &base)
}

/// Check service-file text; relative paths in it are resolved against `base`.
pub fn parse(text: &str, path: &str, base: &Path) -> Result<ServiceSpec, ServiceError> {
    let raw: RawFile = toml::from_str(text).map_err(|e| ServiceError::Parse { path: path.to_owned(), message: e.to_string() })?;
    let invalid =
        |field: String, value: String, rule: &str| ServiceError::Invalid { path: path.to_owned(), field, value, rule: rule.to_owned() };

    let s = &raw.service;
    let placement = match s.placement.as_deref() {
        None | Some("round_robin") => Placement::RoundRobin,
        Some("none") => Placement::None,
        Some(v) => return Err(invalid("service.placement".into(), format!("{v:?}"), "must be \"round_robin\" or \"none\"")),
    };
    let fifo = match s.fifo {
        None => None,
        Some(p) if (1..=99).contains(&p) => Some(p as i32),
        Some(p) => return Err(invalid("service.fifo".into(), p.to_string(), "must be a SCHED_FIFO priority in 1..=99")),
    };
    let max_memory = match &s.max_memory {
        None => shared_types::loop_file::DEFAULT_MAX_MEMORY,
        Some(v) => shared_types::number::parse_bytes(v).map_err(|e| invalid("service.max_memory".into(), format!("{v:?}"), &e))?,
    };
    let out = match &s.out {
        None => None,
        Some(v) if v.trim().is_empty() => return Err(invalid("service.out".into(), format!("{v:?}"), "must not be empty")),
        Some(v) => Some(base.join(v)),
    };

    if raw.loops.is_empty() {
        return Err(invalid("loops".into(), "[]".into(), "a service hosts at least one loop: add a [[loops]] table"));
    }
    if raw.loops.len() > MAX_LOOPS {
        return Err(invalid("loops".into(), format!("{} tables", raw.loops.len()), &format!("at most {MAX_LOOPS} loops in one service")));
    }
    let ncpu = available_cpus();
    let mut loops: Vec<LoopSpec> = Vec::with_capacity(raw.loops.len());
    for (i, l) in raw.loops.iter().enumerate() {
        let key = |k: &str| format!("loops[{i}].{k}");
        let name_text = l.name.as_deref().ok_or_else(|| invalid(key("name"), "(missing)".into(), "every loop needs a name"))?;
        let name = LoopName::new(name_text).map_err(|e| invalid(key("name"), format!("{name_text:?}"), e.rule))?;
        if let Some(j) = loops.iter().position(|o| o.name == name) {
            return Err(invalid(key("name"), format!("{name_text:?}"), &format!("loop names must be unique (also loops[{j}].name)")));
        }
        let scenario = l
            .scenario
            .as_deref()
            .ok_or_else(|| invalid(key("scenario"), "(missing)".into(), "a built-in scenario name or a loop file path"))?;
        let scenario_arg = if plant_process::scenarios::builtin_names().contains(&scenario) {
            scenario.to_owned()
        } else {
            base.join(scenario).to_string_lossy().into_owned()
        };
        let external_plant = match l.plant.as_deref() {
            None | Some("spawn") => false,
            Some("external") => true,
            Some(v) => return Err(invalid(key("plant"), format!("{v:?}"), "must be \"spawn\" (start plant-process) or \"external\"")),
        };
        let controller = parse_with(&l.controller, ControllerKind::Madrpc, &key("controller"), &invalid)?;
        let mode = parse_with(&l.mode, Mode::Realtime, &key("mode"), &invalid)?;
        let wait = parse_with(&l.wait, WaitStrategy::Event, &key("wait"), &invalid)?;
        let ts_wall = duration(&l.ts_wall, &key("ts_wall"), &invalid)?;
        if ts_wall.is_some_and(|d| d.is_zero()) {
            return Err(invalid(key("ts_wall"), format!("{:?}", l.ts_wall.as_deref().unwrap_or("")), "must be > 0"));
        }
        let connect_timeout = duration(&l.connect_timeout, &key("connect_timeout"), &invalid)?.unwrap_or(Duration::from_secs(60));
        let restart_plant = count(l.restart_plant, 3, 100, &key("restart_plant"), &invalid)?;
        let watchdog_misses = l.watchdog_misses.map(|v| count(Some(v), 0, 1_000_000, &key("watchdog_misses"), &invalid)).transpose()?;
        let lost_after = count(l.lost_after, 3, 1_000_000, &key("lost_after"), &invalid)?;
        if lost_after == 0 {
            return Err(invalid(key("lost_after"), "0".into(), "must be >= 1"));
        }
        let qp_budget = l.qp_budget.unwrap_or(0.5);
        if !(qp_budget > 0.0 && qp_budget <= 1.0) {
            return Err(invalid(key("qp_budget"), qp_budget.to_string(), "must be in (0, 1] (a share of Ts_wall)"));
        }
        let y_plausible = l.y_plausible.unwrap_or(1e9);
        if !(y_plausible > 0.0) {
            return Err(invalid(key("y_plausible"), y_plausible.to_string(), "must be a number > 0"));
        }
        let cpu = cpu_index(l.cpu, ncpu, &key("cpu"), &invalid)?;
        let plant_cpu = cpu_index(l.plant_cpu, ncpu, &key("plant_cpu"), &invalid)?;
        if external_plant && (plant_cpu.is_some() || l.restart_plant.is_some() || l.watchdog_misses.is_some()) {
            let k = if plant_cpu.is_some() {
                "plant_cpu"
            } else if l.restart_plant.is_some() {
                "restart_plant"
            } else {
                "watchdog_misses"
            };
            return Err(invalid(key(k), "(set)".into(), "applies to a spawned plant only, and this loop's plant is external"));
        }
        let out_text = l.out.clone().unwrap_or_else(|| name_text.to_owned());
        let out = relative_dir(&out_text).map_err(|rule| invalid(key("out"), format!("{out_text:?}"), rule))?;
        if let Some(j) = loops.iter().position(|o| o.out.starts_with(&out) || out.starts_with(&o.out)) {
            return Err(invalid(
                key("out"),
                format!("{out_text:?}"),
                &format!("two loops may not write the same folder, nor one inside the other (loops[{j}].out is {:?})", loops[j].out),
            ));
        }
        loops.push(LoopSpec {
            name,
            scenario_arg,
            external_plant,
            controller,
            mode,
            ts_wall,
            wait,
            out,
            connect_timeout,
            restart_plant,
            watchdog_misses,
            settings: LoopSettings { qp_budget_share: qp_budget, lost_after, y_plausible, ..Default::default() },
            cpu,
            plant_cpu,
        });
    }
    Ok(ServiceSpec { path: path.to_owned(), out, placement, fifo, mlock: s.mlock.unwrap_or(false), max_memory, loops })
}

/// Every loop file loaded and checked by its own rules, an external model only where the plant is
/// external, and all loops' memory estimates together within `max_memory`: what `madrpc run`
/// refuses for one loop, refused for the service before any loop starts.
pub fn check_loop_files(spec: &ServiceSpec) -> Result<(), ServiceError> {
    let mut total = Vec::with_capacity(spec.loops.len());
    for (i, l) in spec.loops.iter().enumerate() {
        let lf = |source| ServiceError::LoopFile {
            path: spec.path.clone(),
            loop_name: l.name.to_string(),
            field: format!("loops[{i}].scenario"),
            source: Box::new(source),
        };
        let s = crate::loops::load(&l.scenario_arg).map_err(lf)?;
        if s.is_external() && !l.external_plant {
            return Err(ServiceError::Invalid {
                path: spec.path.clone(),
                field: format!("loops[{i}].plant"),
                value: "\"spawn\"".into(),
                rule: format!("loop file `{}` has model = \"external\": there is no plant to start; set plant = \"external\"", s.name),
            });
        }
        let bytes: u64 = crate::loops::memory_estimate(&s).iter().map(|(_, b)| *b).fold(0, u64::saturating_add);
        total.push((format!("loops[{i}] ({})", l.name), bytes));
    }
    shared_types::loop_file::check_memory(&spec.path, &total, spec.max_memory).map_err(|e| ServiceError::LoopFile {
        path: spec.path.clone(),
        loop_name: "(all)".into(),
        field: "service.max_memory".into(),
        source: Box::new(e),
    })
}

/// CPUs this process may run on.
pub fn available_cpus() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn parse_with<T: std::str::FromStr<Err = String>>(
    v: &Option<String>,
    default: T,
    field: &str,
    invalid: &dyn Fn(String, String, &str) -> ServiceError,
) -> Result<T, ServiceError> {
    match v {
        None => Ok(default),
        Some(t) => t.parse::<T>().map_err(|e| invalid(field.to_owned(), format!("{t:?}"), &e)),
    }
}

fn duration(
    v: &Option<String>,
    field: &str,
    invalid: &dyn Fn(String, String, &str) -> ServiceError,
) -> Result<Option<Duration>, ServiceError> {
    v.as_deref().map(|t| shared_types::duration::parse_duration(t).map_err(|e| invalid(field.to_owned(), format!("{t:?}"), &e))).transpose()
}

fn count(
    v: Option<i64>,
    default: u32,
    max: u32,
    field: &str,
    invalid: &dyn Fn(String, String, &str) -> ServiceError,
) -> Result<u32, ServiceError> {
    match v {
        None => Ok(default),
        Some(n) if (0..=max as i64).contains(&n) => Ok(n as u32),
        Some(n) => Err(invalid(field.to_owned(), n.to_string(), &format!("must be an integer in 0..={max}"))),
    }
}

fn cpu_index(
    v: Option<i64>,
    ncpu: usize,
    field: &str,
    invalid: &dyn Fn(String, String, &str) -> ServiceError,
) -> Result<Option<usize>, ServiceError> {
    match v {
        None => Ok(None),
        Some(c) if c >= 0 && (c as usize) < ncpu => Ok(Some(c as usize)),
        Some(c) => {
            Err(invalid(field.to_owned(), c.to_string(), &format!("must be a CPU index in 0..{ncpu} (the CPUs available to the service)")))
        }
    }
}

/// A loop's output folder: relative, inside the service folder (no `..`, no root), not empty.
fn relative_dir(text: &str) -> Result<PathBuf, &'static str> {
    let p = Path::new(text);
    let mut clean = PathBuf::new();
    for c in p.components() {
        match c {
            Component::Normal(s) => clean.push(s),
            Component::CurDir => {}
            Component::ParentDir => return Err("must stay inside the service's folder (no `..`)"),
            Component::RootDir | Component::Prefix(_) => return Err("must be relative to the service's folder"),
        }
    }
    if clean.as_os_str().is_empty() {
        return Err("must name a folder inside the service's folder (service.json is written at its top)");
    }
    Ok(clean)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refused(text: &str) -> (String, String) {
        match parse(text, "t.toml", Path::new("/base")) {
            Err(ServiceError::Invalid { field, rule, .. }) => (field, rule),
            other => panic!("expected a refusal, got {other:?}"),
        }
    }

    #[test]
    fn a_complete_file_is_read_with_its_defaults() {
        let s = parse(
            "[service]\nplacement = \"none\"\nfifo = 40\n[[loops]]\nname = \"a\"\nscenario = \"gf\"\nmode = \"lockstep\"\n\
             [[loops]]\nname = \"b\"\nscenario = \"my/loop.toml\"\nplant = \"external\"\nts_wall = \"1ms\"\nwait = \"spin\"\nout = \"x/b\"\n",
            "t.toml",
            Path::new("/base"),
        )
        .unwrap();
        assert_eq!(s.placement, Placement::None);
        assert_eq!(s.fifo, Some(40));
        assert_eq!(s.loops.len(), 2);
        let (a, b) = (&s.loops[0], &s.loops[1]);
        assert_eq!((a.scenario_arg.as_str(), a.mode, a.wait, a.external_plant), ("gf", Mode::Lockstep, WaitStrategy::Event, false));
        assert_eq!((a.out.as_path(), a.restart_plant, a.connect_timeout), (Path::new("a"), 3, Duration::from_secs(60)));
        assert_eq!(b.scenario_arg, "/base/my/loop.toml");
        assert_eq!(
            (b.mode, b.wait, b.ts_wall, b.external_plant),
            (Mode::Realtime, WaitStrategy::Spin, Some(Duration::from_millis(1)), true)
        );
        assert_eq!(b.out, PathBuf::from("x/b"));
    }

    #[test]
    fn every_rule_names_its_field() {
        let one = |extra: &str| format!("[[loops]]\nname = \"a\"\nscenario = \"gf\"\n{extra}");
        let two = |extra: &str| format!("{}[[loops]]\nname = \"b\"\nscenario = \"gf\"\n{extra}", one(""));
        let cases: Vec<(String, &str, &str)> = vec![
            (String::new(), "loops", "at least one loop"),
            ("[[loops]]\nscenario = \"gf\"\n".into(), "loops[0].name", "needs a name"),
            ("[[loops]]\nname = \"a/b\"\nscenario = \"gf\"\n".into(), "loops[0].name", "only ASCII"),
            ("[[loops]]\nname = \"a\"\n".into(), "loops[0].scenario", "scenario"),
            (format!("{}[[loops]]\nname = \"a\"\nscenario = \"gf\"\n", one("")), "loops[1].name", "unique"),
            (two("out = \"a\""), "loops[1].out", "same folder"),
            (two("out = \"a/inner\""), "loops[1].out", "one inside the other"),
            (one("out = \"../up\""), "loops[0].out", "no `..`"),
            (one("out = \"/abs\""), "loops[0].out", "relative"),
            (one("out = \".\""), "loops[0].out", "inside the service"),
            (one("plant = \"remote\""), "loops[0].plant", "spawn"),
            (one("mode = \"fast\""), "loops[0].mode", "lockstep"),
            (one("wait = \"nap\""), "loops[0].wait", "spin"),
            (one("ts_wall = \"fast\""), "loops[0].ts_wall", ""),
            (one("ts_wall = \"0ms\""), "loops[0].ts_wall", "> 0"),
            (one("qp_budget = 1.5"), "loops[0].qp_budget", "(0, 1]"),
            (one("lost_after = 0"), "loops[0].lost_after", ">= 1"),
            (one("restart_plant = -1"), "loops[0].restart_plant", "0..="),
            (one("y_plausible = nan"), "loops[0].y_plausible", "> 0"),
            (one("cpu = 100000"), "loops[0].cpu", "CPU index"),
            (one("plant = \"external\"\nplant_cpu = 0"), "loops[0].plant_cpu", "spawned plant only"),
            (format!("[service]\nfifo = 0\n{}", one("")), "service.fifo", "1..=99"),
            (format!("[service]\nplacement = \"edf\"\n{}", one("")), "service.placement", "round_robin"),
            (format!("[service]\nmax_memory = \"lots\"\n{}", one("")), "service.max_memory", ""),
        ];
        for (text, field, rule) in cases {
            let (f, r) = refused(&text);
            assert_eq!(f, field, "{text}");
            assert!(r.contains(rule), "{field}: rule {r:?} should mention {rule:?}");
        }
    }

    #[test]
    fn too_many_loops_and_unknown_keys_are_refused() {
        let mut text = String::new();
        for i in 0..=MAX_LOOPS {
            text.push_str(&format!("[[loops]]\nname = \"l{i}\"\nscenario = \"gf\"\n"));
        }
        let (f, r) = refused(&text);
        assert_eq!(f, "loops");
        assert!(r.contains(&format!("at most {MAX_LOOPS}")), "{r}");
        match parse("[[loops]]\nname = \"a\"\nscenario = \"gf\"\nspeed = 3\n", "t.toml", Path::new("/")) {
            Err(ServiceError::Parse { message, .. }) => assert!(message.contains("speed"), "{message}"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn an_oversized_file_is_refused_before_it_is_read() {
        let dir = std::env::temp_dir().join(format!("madrpc-serve-big-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("big.toml");
        std::fs::write(&p, vec![b'#'; MAX_SERVICE_FILE_BYTES as usize + 1]).unwrap();
        assert!(matches!(load(&p), Err(ServiceError::TooLarge { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn loop_files_are_checked_by_their_own_rules_and_memory_in_total() {
        let spec = parse("[[loops]]\nname = \"a\"\nscenario = \"no-such-loop\"\n", "t.toml", Path::new("/")).unwrap();
        match check_loop_files(&spec) {
            Err(ServiceError::LoopFile { field, .. }) => assert_eq!(field, "loops[0].scenario"),
            other => panic!("{other:?}"),
        }
        let spec = parse("[service]\nmax_memory = \"1K\"\n[[loops]]\nname = \"a\"\nscenario = \"gf\"\n", "t.toml", Path::new("/")).unwrap();
        match check_loop_files(&spec) {
            Err(ServiceError::LoopFile { field, .. }) => assert_eq!(field, "service.max_memory"),
            other => panic!("{other:?}"),
        }
        let ok = parse(
            "[[loops]]\nname = \"a\"\nscenario = \"gf\"\n[[loops]]\nname = \"b\"\nscenario = \"dcmotor\"\n",
            "t.toml",
            Path::new("/"),
        )
        .unwrap();
        check_loop_files(&ok).unwrap();
    }

    #[test]
    fn the_example_service_file_is_valid() {
        let p = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/three_loops.service.toml"));
        let spec = load(p).unwrap();
        assert_eq!(spec.loops.len(), 3);
        assert!(Path::new(&spec.loops[2].scenario_arg).is_file(), "{}", spec.loops[2].scenario_arg);
        check_loop_files(&spec).unwrap();
    }
}
