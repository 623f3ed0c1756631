//! The remote commands against servers that misbehave: each a few lines of
//! socket code on a free loopback port (a thread per connection), saying
//! exactly the wrong thing.
//!
//! A redirect to another host is refused without a request reaching that
//! host; an endless JSON body and an endless event stream end with their
//! error and exit status while the command's memory stays bounded (its
//! peak resident set, VmHWM, read from /proc while it runs); a result
//! streamed to stdout is given up at `--timeout`, as is a server that sends
//! a byte every 5 s; a page token that comes round again ends `jobs`.

use crate::support::binary;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const JOB: &str = "0190c0c0-0000-7000-8000-000000000000";

type Handler = Arc<dyn Fn(&mut TcpStream, &str) + Send + Sync>;

/// A server that reads each request head and hands the socket to its
/// handler; it keeps every head it read.
struct Hostile {
    url: String,
    heads: Arc<Mutex<Vec<String>>>,
}

impl Hostile {
    fn start(handler: impl Fn(&mut TcpStream, &str) + Send + Sync + 'static) -> Hostile {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let url = format!("http://{}", listener.local_addr().expect("address"));
        let heads = Arc::new(Mutex::new(Vec::new()));
        let handler: Handler = Arc::new(handler);
        let kept = heads.clone();
        std::thread::spawn(move || {
            for stream in listener.incoming() {
                let Ok(mut stream) = stream else { return };
                let handler = handler.clone();
                let kept = kept.clone();
                std::thread::spawn(move || {
                    let mut head = Vec::new();
                    let mut buf = [0u8; 4096];
                    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
                        match stream.read(&mut buf) {
                            Ok(0) | Err(_) => return,
                            Ok(n) => head.extend_from_slice(&buf[..n]),
                        }
                    }
                    let head = String::from_utf8_lossy(&head).into_owned();
                    kept.lock().expect("heads").push(head.clone());
                    handler(&mut stream, &head);
                });
            }
        });
        Hostile { url, heads }
    }

    fn heads(&self) -> Vec<String> {
        self.heads.lock().expect("heads").clone()
    }
}

fn answer(stream: &mut TcpStream, status: &str, extra: &str, body: &[u8]) {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n{extra}Connection: close\r\n\r\n",
        body.len()
    );
    let _ = stream.write_all(head.as_bytes());
    let _ = stream.write_all(body);
}

/// A head, then `piece` for ever (until the client goes).
fn endless(stream: &mut TcpStream, head: &str, piece: &[u8]) {
    if stream.write_all(head.as_bytes()).is_err() {
        return;
    }
    while stream.write_all(piece).is_ok() {}
}

fn job_json(status: &str) -> String {
    format!(
        r#"{{"id":"{JOB}","kind":"simulate","status":"{status}","progress":{{"done":0,"total":1}},"attempts":1,"created_at":"2026-12-25T00:00:00Z"}}"#
    )
}

/// What a command did, and its peak resident memory in MiB.
struct Ran {
    code: i32,
    stderr: String,
    took: Duration,
    peak_mib: u64,
}

/// Runs `chaoslab ARGS` against `url` with stdout thrown away (an endless
/// result would otherwise fill this process), polling its peak memory.
fn run(url: &str, args: &[&str]) -> Ran {
    let mut command = Command::new(binary());
    for (key, _) in std::env::vars() {
        if key.starts_with("CHAOSLAB_") {
            command.env_remove(key);
        }
    }
    command
        .env("CHAOSLAB_URL", url)
        .env("CHAOSLAB_RETRY_SECONDS", "2")
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let started = Instant::now();
    let mut child = command.spawn().expect("chaoslab starts");
    let mut pipe = child.stderr.take().expect("stderr");
    let stderr = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = pipe.read_to_string(&mut text);
        text
    });
    let status_file = format!("/proc/{}/status", child.id());
    let mut peak_kib = 0u64;
    let status = loop {
        if let Ok(status) = std::fs::read_to_string(&status_file)
            && let Some(kib) = status
                .lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|rest| rest.split_whitespace().next())
                .and_then(|n| n.parse::<u64>().ok())
        {
            peak_kib = peak_kib.max(kib);
        }
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        if started.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("chaoslab {args:?} ran over a minute");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Ran {
        code: status.code().unwrap_or(-1),
        stderr: stderr.join().expect("stderr"),
        took: started.elapsed(),
        peak_mib: peak_kib / 1024,
    }
}

#[test]
fn a_redirect_to_another_host_is_refused_and_never_carries_the_token() {
    let other =
        Hostile::start(|stream, _| answer(stream, "200 OK", "", job_json("succeeded").as_bytes()));
    let location = format!("Location: {}/v1/jobs/{JOB}\r\n", other.url);
    let first = Hostile::start(move |stream, _| answer(stream, "302 Found", &location, b""));
    for args in [
        vec!["status", JOB, "--token", "lab-secret"],
        vec!["result", JOB, "--token", "lab-secret"],
        vec!["cancel", JOB, "--token", "lab-secret"],
    ] {
        let ran = run(&first.url, &args);
        assert_eq!(ran.code, 1, "{args:?}: {}", ran.stderr);
        assert!(
            ran.stderr.contains("a redirect to") && ran.stderr.contains(&other.url),
            "{}",
            ran.stderr
        );
    }
    assert_eq!(first.heads().len(), 3);
    assert!(first.heads()[0].contains("lab-secret"));
    assert!(other.heads().is_empty(), "{:?}", other.heads());
}

#[test]
fn an_endless_json_body_is_refused_with_memory_bounded() {
    let server = Hostile::start(|stream, _| {
        endless(
            stream,
            "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n\r\n",
            &[b'['; 65536],
        );
    });
    let ran = run(&server.url, &["status", JOB]);
    assert_eq!(ran.code, 1, "{}", ran.stderr);
    assert!(
        ran.stderr.contains("bytes read into memory"),
        "{}",
        ran.stderr
    );
    assert!(ran.peak_mib < 100, "{} MiB", ran.peak_mib);
}

#[test]
fn an_endless_result_streams_to_stdout_until_the_timeout() {
    let server = Hostile::start(|stream, _| {
        endless(
            stream,
            "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n\r\n",
            &[b'7'; 65536],
        );
    });
    let ran = run(&server.url, &["result", JOB, "--timeout", "3"]);
    assert_eq!(ran.code, 3, "{}", ran.stderr);
    assert!(
        ran.stderr.contains("within --timeout 3 s"),
        "{}",
        ran.stderr
    );
    assert!(ran.took < Duration::from_secs(6), "{:?}", ran.took);
    assert!(ran.peak_mib < 100, "{} MiB", ran.peak_mib);
}

#[test]
fn an_endless_event_stream_ends_the_watch_with_memory_bounded() {
    let server = Hostile::start(|stream, head| {
        if head.lines().next().is_some_and(|l| l.contains("/events")) {
            endless(
                stream,
                "HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\n\r\n",
                &[b'x'; 65536],
            );
        } else {
            answer(stream, "200 OK", "", job_json("running").as_bytes());
        }
    });
    let ran = run(&server.url, &["watch", JOB]);
    assert_eq!(ran.code, 1, "{}", ran.stderr);
    assert!(ran.stderr.contains("line is longer"), "{}", ran.stderr);
    assert!(ran.peak_mib < 100, "{} MiB", ran.peak_mib);
}

#[test]
fn a_byte_every_five_seconds_is_given_up_at_the_timeout() {
    let server = Hostile::start(|stream, _| {
        let body = job_json("queued");
        let whole = format!(
            "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        );
        for byte in whole.as_bytes() {
            if stream.write_all(&[*byte]).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_secs(5));
        }
    });
    let ran = run(&server.url, &["status", JOB, "--timeout", "6"]);
    assert_eq!(ran.code, 3, "{}", ran.stderr);
    assert!(
        ran.stderr.contains("within --timeout 6 s"),
        "{}",
        ran.stderr
    );
    assert!(
        ran.took > Duration::from_millis(5500) && ran.took < Duration::from_secs(9),
        "{:?}",
        ran.took
    );
}

#[test]
fn a_page_token_that_comes_round_again_ends_the_listing() {
    let server = Hostile::start(|stream, _| {
        let page = format!(
            r#"{{"jobs":[{}],"next_page_token":"same"}}"#,
            job_json("queued")
        );
        answer(stream, "200 OK", "", page.as_bytes());
    });
    let ran = run(&server.url, &["jobs"]);
    assert_eq!(ran.code, 1, "{}", ran.stderr);
    assert!(ran.stderr.contains("a second time"), "{}", ran.stderr);
    assert_eq!(server.heads().len(), 2);
}
