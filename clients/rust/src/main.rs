//! graphmpc-client: solve once over Zenoh and print the SolveReply, or stream states and print
//! each Plan. Payloads are the JSON of schemas/json/*.schema.json; only a Zenoh library and a
//! JSON library are needed to talk to a graphmpc service.
//!
//!     graphmpc-client --instance circle --state state.json [--connect tcp/127.0.0.1:7447]
//!                     [--t 0.0] [--timeout 10] [--stream N [--rate 20]]
//!                     [--detail first_control|plan|full]
//!                     [--secure DIR [--role viewer|planner|operator]]
//!
//! `--detail` sets SolveRequest.detail: how much of the solve the reply carries (default full,
//! everything; plan: controls and states; first_control: controls = [u_0] only). A stream's
//! answers are Plans, always full, so it takes no `--detail`.
//!
//! `--secure DIR` talks to `graphmpc serve --secure DIR` (docs/security.md): mutual TLS with the
//! certificates of `graphmpc certs DIR` (ca.pem, <role>.pem, <role>.key), the same zenoh
//! configuration as the Python client's (schemas/session.py), and the default endpoint becomes
//! tls/127.0.0.1:7447.
//!
//! Exit codes: 0 ok, 1 usage or I/O, 2 the service answered with an ErrorReply (printed on
//! stderr), 3 no answer (nobody serves the instance, timeout, or a secured service dropped what
//! the role may not do).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use zenoh::bytes::Encoding;
use zenoh::query::ConsolidationMode;
use zenoh::sample::SampleKind;
use zenoh::{Config, Wait};

const PREFIX: &str = "graphmpc/@v1";
const ROLES: [&str; 3] = ["viewer", "planner", "operator"];
const DETAILS: [&str; 3] = ["first_control", "plan", "full"];

struct Args {
    instance: String,
    state: String,
    connect: Vec<String>,
    mode: String,
    t: Option<f64>,
    timeout: f64,
    stream: Option<u64>,
    rate: f64,
    secure: Option<PathBuf>,
    role: String,
    detail: Option<String>,
}

fn usage() -> &'static str {
    "usage: graphmpc-client --instance NAME --state FILE [--connect ENDPOINT]... \
     [--mode client|peer] [--t SECONDS] [--timeout SECONDS] [--stream N] [--rate HZ] \
     [--detail first_control|plan|full] [--secure DIR [--role viewer|planner|operator]]\n\
     FILE holds a SolveRequest ({\"state\": {...}, \"t\": ...}) or just the state map \
     ({\"R\": [1,0,0,0], \"p\": [...], \"v\": [...]}); '-' reads stdin.\n\
     DIR is the directory of `graphmpc certs` (ca.pem, ROLE.pem, ROLE.key) for a service \
     started with --secure; --role (default planner) picks the certificate."
}

fn parse_args() -> Result<Args, String> {
    let mut args = Args {
        instance: String::new(),
        state: String::new(),
        connect: vec![],
        mode: "client".into(),
        t: None,
        timeout: 10.0,
        stream: None,
        rate: 20.0,
        secure: None,
        role: "planner".into(),
        detail: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "-h" || flag == "--help" {
            return Err(String::new());
        }
        let mut value = || it.next().ok_or_else(|| format!("{flag} needs a value"));
        let num = |v: String| {
            v.parse::<f64>()
                .map_err(|_| format!("{flag}: not a number: {v}"))
        };
        match flag.as_str() {
            "--instance" => args.instance = value()?,
            "--state" => args.state = value()?,
            "--connect" => args.connect.push(value()?),
            "--mode" => args.mode = value()?,
            "--t" => args.t = Some(num(value()?)?),
            "--timeout" => args.timeout = num(value()?)?,
            "--rate" => args.rate = num(value()?)?,
            "--secure" => args.secure = Some(PathBuf::from(value()?)),
            "--role" => args.role = value()?,
            "--detail" => args.detail = Some(value()?),
            "--stream" => {
                let v = value()?;
                args.stream = Some(
                    v.parse()
                        .map_err(|_| format!("--stream: not a count: {v}"))?,
                )
            }
            _ => return Err(format!("unknown argument {flag}")),
        }
    }
    if args.instance.is_empty() || args.state.is_empty() {
        return Err("--instance and --state are required".into());
    }
    if args.mode != "client" && args.mode != "peer" {
        return Err(format!("--mode must be client or peer, got {}", args.mode));
    }
    let positive = |x: f64| x.is_finite() && x > 0.0;
    if !positive(args.rate) || !positive(args.timeout) {
        return Err("--rate and --timeout must be > 0".into());
    }
    if !ROLES.contains(&args.role.as_str()) {
        return Err(format!(
            "--role must be one of {}, got {}",
            ROLES.join(", "),
            args.role
        ));
    }
    if let Some(detail) = &args.detail {
        if !DETAILS.contains(&detail.as_str()) {
            return Err(format!(
                "--detail must be one of {}, got {detail}",
                DETAILS.join(", ")
            ));
        }
        if args.stream.is_some() && detail != "full" {
            return Err("--detail: a stream's answers are Plans, always full".into());
        }
    }
    if args.connect.is_empty() {
        let scheme = if args.secure.is_some() { "tls" } else { "tcp" };
        args.connect.push(format!("{scheme}/127.0.0.1:7447"));
    }
    if args.secure.is_some() {
        // Plain tcp/ beside tls/ would be a way round the certificates (as in schemas/session.py).
        if let Some(plain) = args.connect.iter().find(|e| !e.starts_with("tls/")) {
            return Err(format!(
                "--secure: connect endpoint {plain} is not TLS (use tls/HOST:PORT, e.g. \
                 tls/127.0.0.1:7447)"
            ));
        }
    }
    Ok(args)
}

/// The request body: a SolveRequest object, or a bare state map wrapped into one.
fn read_request(args: &Args) -> Result<Value, String> {
    let text = if args.state == "-" {
        std::io::read_to_string(std::io::stdin()).map_err(|e| format!("stdin: {e}"))?
    } else {
        std::fs::read_to_string(&args.state).map_err(|e| format!("{}: {e}", args.state))?
    };
    let value: Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: not JSON: {e}", args.state))?;
    let mut request = match value {
        Value::Object(ref m) if m.contains_key("state") => value,
        Value::Object(_) => json!({ "state": value }),
        _ => return Err(format!("{}: expected a JSON object", args.state)),
    };
    if let Some(t) = args.t {
        request["t"] = json!(t);
    }
    if let Some(detail) = &args.detail {
        request["detail"] = json!(detail);
    }
    Ok(request)
}

fn open(args: &Args) -> Result<zenoh::Session, String> {
    let mut config = Config::default();
    let set = |c: &mut Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| format!("config {k}: {e}"))
    };
    set(&mut config, "mode", json!(args.mode).to_string())?;
    set(
        &mut config,
        "connect/endpoints",
        json!(args.connect).to_string(),
    )?;
    // Same rule as the service: nothing leaves the machine unless configured to.
    set(&mut config, "scouting/multicast/enabled", "false".into())?;
    if args.mode == "peer" {
        set(&mut config, "listen/endpoints", "[]".into())?;
    }
    if let Some(dir) = &args.secure {
        let (tls, protocols) = tls_config(dir, &args.role)?;
        set(&mut config, "transport/link/tls", tls.to_string())?;
        set(
            &mut config,
            "transport/link/protocols",
            protocols.to_string(),
        )?;
    }
    let hint = match &args.secure {
        Some(dir) => format!(
            " (is a `graphmpc serve --secure` listening there, with a certificate issued by {}?)",
            dir.join("ca.pem").display()
        ),
        None if args.connect.iter().any(|e| e.starts_with("tls/")) => {
            " (a secured service needs --secure DIR: the certificates of `graphmpc certs`)".into()
        }
        None => String::new(),
    };
    zenoh::open(config)
        .wait()
        .map_err(|e| format!("cannot open a zenoh session: {e}{hint}"))
}

/// The TLS part of a client's zenoh configuration, key for key what schemas/session.py sets for
/// `Client(secure=DIR, role=ROLE)`: mutual TLS with the role's certificate, the service's
/// name verified, and TLS the only link protocol.
fn tls_config(dir: &Path, role: &str) -> Result<(Value, Value), String> {
    let file = |name: String| -> Result<String, String> {
        let path = dir.join(name);
        if !path.is_file() {
            return Err(format!(
                "--secure {}: {} is missing (make it: graphmpc certs {})",
                dir.display(),
                path.display(),
                dir.display()
            ));
        }
        Ok(path.to_string_lossy().into_owned())
    };
    let tls = json!({
        "root_ca_certificate": file("ca.pem".into())?,
        "enable_mtls": true,
        "connect_certificate": file(format!("{role}.pem"))?,
        "connect_private_key": file(format!("{role}.key"))?,
        "verify_name_on_connect": true,
    });
    Ok((tls, json!(["tls"])))
}

fn key(instance: &str, suffix: &str) -> String {
    format!("{PREFIX}/{instance}/{suffix}")
}

fn is_alive(session: &zenoh::Session, instance: &str) -> bool {
    match session
        .liveliness()
        .get(key(instance, "alive"))
        .timeout(Duration::from_secs(2))
        .wait()
    {
        Ok(replies) => replies.recv().map(|r| r.result().is_ok()).unwrap_or(false),
        Err(_) => false,
    }
}

enum Outcome {
    Reply(String),
    Error(String),
    NoReply,
}

/// One query: the first good reply wins; an `unknown_instance` error from one service does not
/// hide the good reply of another (several services share one network), so keep listening.
fn solve(session: &zenoh::Session, args: &Args, body: &Value) -> Result<Outcome, String> {
    let replies = session
        .get(key(&args.instance, "solve"))
        .payload(body.to_string())
        .encoding(Encoding::APPLICATION_JSON)
        // Replies as they come: the default consolidation holds them until the query completes.
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs_f64(args.timeout))
        .wait()
        .map_err(|e| format!("query failed: {e}"))?;
    let mut unknown: Option<String> = None;
    while let Ok(reply) = replies.recv() {
        match reply.result() {
            Ok(sample) => {
                let text = sample
                    .payload()
                    .try_to_string()
                    .map_err(|e| e.to_string())?;
                return Ok(Outcome::Reply(text.into_owned()));
            }
            Err(err) => {
                let text = err
                    .payload()
                    .try_to_string()
                    .map_err(|e| e.to_string())?
                    .into_owned();
                let code = serde_json::from_str::<Value>(&text)
                    .ok()
                    .and_then(|v| v["code"].as_str().map(str::to_owned));
                if code.as_deref() == Some("unknown_instance") {
                    unknown = Some(text);
                } else {
                    return Ok(Outcome::Error(text));
                }
            }
        }
    }
    Ok(unknown.map(Outcome::Error).unwrap_or(Outcome::NoReply))
}

#[derive(Default)]
struct Tally {
    plans: u64,
    errors: u64,
    last_seq: Option<u64>,
}

impl Tally {
    fn handle(&mut self, (ok, text): (bool, String)) {
        if ok {
            self.plans += 1;
            self.last_seq = serde_json::from_str::<Value>(&text)
                .ok()
                .and_then(|v| v["seq"].as_u64());
            println!("{text}");
        } else {
            self.errors += 1;
            eprintln!("{text}");
        }
    }
}

/// Put N StateUpdates at --rate and print every Plan (and ErrorReply) the service publishes.
fn stream(session: &zenoh::Session, args: &Args, body: &Value, n: u64) -> Result<ExitCode, String> {
    let (tx, rx) = std::sync::mpsc::channel::<(bool, String)>();
    let tx_err = tx.clone();
    let _plans = session
        .declare_subscriber(key(&args.instance, "plan"))
        .callback(move |s| {
            if s.kind() == SampleKind::Put {
                let _ = tx.send((true, s.payload().try_to_string().unwrap_or_default().into()));
            }
        })
        .wait()
        .map_err(|e| e.to_string())?;
    let _errors = session
        .declare_subscriber(key(&args.instance, "error"))
        .callback(move |s| {
            let _ = tx_err.send((
                false,
                s.payload().try_to_string().unwrap_or_default().into(),
            ));
        })
        .wait()
        .map_err(|e| e.to_string())?;
    let publisher = session
        .declare_publisher(key(&args.instance, "state"))
        .encoding(Encoding::APPLICATION_JSON)
        .wait()
        .map_err(|e| e.to_string())?;
    // Subscriptions travel to the service's router asynchronously; give them a moment so the
    // first plans are not missed.
    std::thread::sleep(Duration::from_millis(300));

    let t0 = body["t"].as_f64().unwrap_or(0.0);
    let period = Duration::from_secs_f64(1.0 / args.rate);
    let mut tally = Tally::default();
    for seq in 0..n {
        let mut update = body.clone();
        update["seq"] = json!(seq);
        update["t"] = json!(t0 + seq as f64 / args.rate);
        publisher
            .put(update.to_string())
            .wait()
            .map_err(|e| e.to_string())?;
        let next = Instant::now() + period;
        while let Some(left) = next.checked_duration_since(Instant::now()) {
            match rx.recv_timeout(left) {
                Ok(item) => tally.handle(item),
                Err(_) => break,
            }
        }
    }
    // The newest state wins in the service, so the last seq always gets a plan.
    let last = n.saturating_sub(1);
    let deadline = Instant::now() + Duration::from_secs_f64(args.timeout);
    while tally.last_seq != Some(last) && tally.errors == 0 {
        let Some(left) = deadline.checked_duration_since(Instant::now()) else {
            break;
        };
        match rx.recv_timeout(left) {
            Ok(item) => tally.handle(item),
            Err(_) => break,
        }
    }
    let Tally {
        plans,
        errors,
        last_seq,
    } = tally;
    eprintln!("streamed {n} states, received {plans} plans, {errors} errors");
    if args.secure.is_some() && args.role == "viewer" && plans == 0 {
        // A denied put is dropped without a word.
        eprintln!(
            "role viewer may not put state: the secured service drops the puts; streaming \
             needs --role planner or operator (docs/security.md)"
        );
    }
    Ok(if errors > 0 {
        ExitCode::from(2)
    } else if last_seq == Some(last) {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(3)
    })
}

fn run() -> Result<ExitCode, String> {
    let args = match parse_args() {
        Ok(a) => a,
        Err(msg) => {
            if !msg.is_empty() {
                eprintln!("graphmpc-client: {msg}");
            }
            eprintln!("{}", usage());
            return Ok(ExitCode::from(if msg.is_empty() { 0 } else { 1 }));
        }
    };
    let body = read_request(&args)?;
    let session = open(&args)?;
    let code = if let Some(n) = args.stream {
        stream(&session, &args, &body, n)?
    } else {
        let start = Instant::now();
        match solve(&session, &args, &body)? {
            Outcome::Reply(text) => {
                println!("{text}");
                ExitCode::SUCCESS
            }
            Outcome::Error(text) => {
                eprintln!("{text}");
                ExitCode::from(2)
            }
            Outcome::NoReply => {
                // zenoh may end a query early with no reply (a denied one does, measured on
                // 1.10.2), or at the timeout: say which.
                let waited = start.elapsed().as_secs_f64();
                let when = if waited < 0.9 * args.timeout {
                    format!("the query ended after {waited:.2} s")
                } else {
                    format!("nothing within {} s", args.timeout)
                };
                let why = if is_alive(&session, &args.instance) {
                    "it is alive but did not answer"
                } else {
                    "no service holds its alive token (unknown instance?)"
                };
                // Zenoh's access control drops a denied query without a reply: say so.
                let hint = match (&args.secure, args.role.as_str()) {
                    (Some(_), "viewer") => {
                        " (role viewer may not query solve: the secured service drops the \
                         query without a reply; solving needs --role planner or operator, \
                         docs/security.md)"
                    }
                    (Some(_), _) => " (a secured service drops what the role may not do)",
                    (None, _) => "",
                };
                eprintln!(
                    "no reply from {} ({when}): {why}{hint}",
                    key(&args.instance, "solve")
                );
                ExitCode::from(3)
            }
        }
    };
    let _ = session.close().wait();
    Ok(code)
}

fn main() -> ExitCode {
    match run() {
        Ok(code) => code,
        Err(msg) => {
            eprintln!("graphmpc-client: {msg}");
            ExitCode::from(1)
        }
    }
}
