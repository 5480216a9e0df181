//! Tests of the safe LCM transport (`mbmpc::lcm::Lcm`) in one process, each on a udpm
//! port of its own with `ttl=0`, using a hand-written message type.

mod common;

use std::time::{Duration, Instant};

use mbmpc::lcm::{DecodeError, EncodeError, Lcm, LcmError, LcmMessage};

/// A hand-written message: fingerprint, `int64_t utime`, `int32_t seq`, `double value`.
#[derive(Debug, Clone, PartialEq)]
struct Ping {
    utime: i64,
    seq: i32,
    value: f64,
}

const PING_FINGERPRINT: u64 = 0x5049_4e47_0000_0001;
const PING_LEN: usize = 8 + 8 + 4 + 8;

impl LcmMessage for Ping {
    const TYPE_NAME: &'static str = "test.ping_t";
    fn fingerprint() -> u64 {
        PING_FINGERPRINT
    }
    fn encode_into(&self, buf: &mut Vec<u8>) -> Result<(), EncodeError> {
        if self.seq < 0 {
            return Err(EncodeError::Length {
                field: "seq",
                len: 0,
                count: self.seq as i64,
            });
        }
        buf.extend_from_slice(&PING_FINGERPRINT.to_be_bytes());
        buf.extend_from_slice(&self.utime.to_be_bytes());
        buf.extend_from_slice(&self.seq.to_be_bytes());
        buf.extend_from_slice(&self.value.to_be_bytes());
        Ok(())
    }
    fn decode(buf: &[u8]) -> Result<Self, DecodeError> {
        if buf.len() < PING_LEN {
            return Err(DecodeError::Truncated {
                offset: buf.len(),
                needed: PING_LEN - buf.len(),
            });
        }
        if buf.len() > PING_LEN {
            return Err(DecodeError::Trailing(buf.len() - PING_LEN));
        }
        let u64_at = |i: usize| u64::from_be_bytes(buf[i..i + 8].try_into().unwrap_or([0; 8]));
        let got = u64_at(0);
        if got != PING_FINGERPRINT {
            return Err(DecodeError::Fingerprint {
                expected: PING_FINGERPRINT,
                got,
            });
        }
        Ok(Ping {
            utime: u64_at(8) as i64,
            seq: i32::from_be_bytes(buf[16..20].try_into().unwrap_or([0; 4])),
            value: f64::from_bits(u64_at(20)),
        })
    }
}

fn ping(seq: i32) -> Ping {
    Ping {
        utime: 1_700_000_000_000_000 + seq as i64,
        seq,
        value: -0.125 * seq as f64,
    }
}

const WAIT: Duration = Duration::from_secs(5);

fn lcm() -> Lcm {
    let url = common::unique_lcm_url();
    Lcm::new(Some(&url)).unwrap_or_else(|e| panic!("creating LCM on {url}: {e}"))
}

/// Handles messages until `inbox` holds `n` or the timeout passes; returns the count.
fn handle_until<T>(lcm: &mut Lcm, inbox: &mbmpc::lcm::Inbox<T>, n: usize) -> usize {
    let deadline = Instant::now() + WAIT;
    while inbox.len() < n && Instant::now() < deadline {
        lcm.handle_timeout(Duration::from_millis(20))
            .expect("handle_timeout");
    }
    inbox.len()
}

/// Lets liblcm's receive thread queue what was published (loopback is fast; this is
/// generous).
fn settle() {
    std::thread::sleep(Duration::from_millis(300));
}

#[test]
fn typed_round_trip() {
    let mut lcm = lcm();
    let inbox = lcm.subscribe::<Ping>("PING").expect("subscribe");
    for seq in 0..3 {
        lcm.publish("PING", &ping(seq)).expect("publish");
    }
    for seq in 0..3 {
        let got = lcm.wait_for(&inbox, WAIT).expect("wait_for");
        assert_eq!(got, Some(ping(seq)), "message {seq}");
    }
    assert_eq!(inbox.dropped(), 0);
    assert_eq!(inbox.received(), 3);
}

#[test]
fn received_carries_channel_and_time() {
    let mut lcm = lcm();
    let inbox = lcm.subscribe::<Ping>("PING_META").expect("subscribe");
    let before = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as i64)
        .unwrap_or(0);
    lcm.publish("PING_META", &ping(7)).expect("publish");
    assert_eq!(handle_until(&mut lcm, &inbox, 1), 1);
    let r = inbox.pop_received().expect("one message");
    assert_eq!(r.msg, ping(7));
    assert_eq!(r.channel, "PING_META");
    assert!(
        r.recv_utime >= before - 1_000_000 && r.recv_utime < before + 10_000_000,
        "recv_utime {} vs {before}",
        r.recv_utime
    );
}

#[test]
fn garbage_on_a_typed_channel_is_counted_not_fatal() {
    let mut lcm = lcm();
    let inbox = lcm.subscribe::<Ping>("TYPED").expect("subscribe");
    let mut wrong_fingerprint = ping(1).encode().expect("encode");
    wrong_fingerprint[0] ^= 0xff;
    let mut trailing = ping(2).encode().expect("encode");
    trailing.push(0);
    let garbage: [&[u8]; 4] = [b"not a message", &[], &wrong_fingerprint, &trailing];
    for g in garbage {
        lcm.publish_raw("TYPED", g).expect("publish garbage");
    }
    lcm.publish("TYPED", &ping(3)).expect("publish good");
    let got = lcm.wait_for(&inbox, WAIT).expect("wait_for");
    assert_eq!(got, Some(ping(3)), "the good message still arrives");
    assert_eq!(inbox.dropped(), 4, "every bad buffer is counted");
    assert!(inbox.is_empty());
    assert!(matches!(
        inbox.last_decode_error(),
        Some(DecodeError::Trailing(1))
    ));
}

#[test]
fn udpm_url_without_port_is_an_error() {
    let start = Instant::now();
    for url in [
        "udpm://239.255.76.67",
        "udpm://239.255.76.67?ttl=0",
        "nonsense",
    ] {
        match Lcm::new(Some(url)) {
            Err(LcmError::Url { url: u, .. }) => assert_eq!(u, url),
            other => panic!("{url:?}: expected a URL error, got {other:?}"),
        }
    }
    assert!(
        start.elapsed() < Duration::from_secs(1),
        "rejected up front"
    );
    let e = Lcm::new(Some("udpm://239.255.76.67")).expect_err("no port");
    assert!(e.to_string().contains("port"), "{e}");
}

#[test]
fn unknown_provider_is_a_create_error_naming_the_url() {
    match Lcm::new(Some("nosuchprovider://x")) {
        Err(LcmError::Create { url }) => assert_eq!(url, "nosuchprovider://x"),
        other => panic!("expected a create error, got {other:?}"),
    }
}

#[test]
fn encode_errors_are_reported_with_the_channel() {
    let lcm = lcm();
    let bad = Ping {
        utime: 0,
        seq: -1,
        value: 0.0,
    };
    match lcm.publish("ENC", &bad) {
        Err(LcmError::Encode {
            channel, type_name, ..
        }) => {
            assert_eq!(channel, "ENC");
            assert_eq!(type_name, "test.ping_t");
        }
        other => panic!("expected an encode error, got {other:?}"),
    }
}

#[test]
fn bad_channel_names_are_errors() {
    let mut lcm = lcm();
    let long = "C".repeat(64);
    for ch in ["", "A\0B", long.as_str()] {
        assert!(
            matches!(lcm.publish_raw(ch, b"x"), Err(LcmError::Channel { .. })),
            "publish on {ch:?}"
        );
        assert!(
            matches!(lcm.subscribe_raw(ch), Err(LcmError::Channel { .. })),
            "subscribe to {ch:?}"
        );
    }
}

/// An in-process LCM (liblcm's `memq://` provider): publishing queues synchronously, so
/// counts do not depend on a receive thread's timing.
fn memq() -> Lcm {
    Lcm::new(Some("memq://")).expect("memq LCM")
}

#[test]
fn drain_empties_the_queue() {
    let mut lcm = memq();
    let inbox = lcm.subscribe::<Ping>("DRAIN").expect("subscribe");
    for seq in 0..10 {
        lcm.publish("DRAIN", &ping(seq)).expect("publish");
    }
    assert_eq!(inbox.len(), 0, "nothing is delivered before handling");
    let handled = lcm.drain().expect("drain");
    assert_eq!(handled, 10);
    assert_eq!(inbox.len(), 10);
    assert!(
        !lcm.handle_timeout(Duration::ZERO).expect("handle"),
        "nothing left"
    );
    assert_eq!(lcm.drain().expect("drain"), 0);
    let seqs: Vec<i32> = std::iter::from_fn(|| inbox.pop()).map(|p| p.seq).collect();
    assert_eq!(seqs, (0..10).collect::<Vec<_>>(), "in order");
}

#[test]
fn drain_over_udpm_handles_what_arrived() {
    let mut lcm = lcm();
    let inbox = lcm.subscribe::<Ping>("DRAIN_UDPM").expect("subscribe");
    for seq in 0..10 {
        lcm.publish("DRAIN_UDPM", &ping(seq)).expect("publish");
    }
    settle();
    let handled = lcm.drain().expect("drain");
    // Normally all 10 have arrived after settle(); under heavy load the rest follow.
    assert_eq!(handled, inbox.len());
    assert_eq!(handle_until(&mut lcm, &inbox, 10), 10);
    assert_eq!(inbox.received(), 10);
}

#[test]
fn queue_capacity_bounds_unhandled_messages() {
    let mut lcm = lcm();
    let small = lcm
        .subscribe_with_capacity::<Ping>("CAP_SMALL", 5)
        .expect("subscribe");
    let default = lcm.subscribe::<Ping>("CAP_DEFAULT").expect("subscribe");
    for seq in 0..20 {
        lcm.publish("CAP_SMALL", &ping(seq)).expect("publish");
        lcm.publish("CAP_DEFAULT", &ping(seq)).expect("publish");
    }
    settle();
    assert_eq!(
        handle_until(&mut lcm, &default, 20),
        20,
        "default capacity (30) holds 20"
    );
    lcm.drain().expect("drain");
    let small_seqs: Vec<i32> = std::iter::from_fn(|| small.pop()).map(|p| p.seq).collect();
    // liblcm 1.3.1 drops the newest when a subscription's queue is full (it lets
    // capacity + 1 through), and so does the inbox behind it.
    assert_eq!(
        small_seqs,
        vec![0, 1, 2, 3, 4],
        "capacity 5 keeps the first 5"
    );
    assert_eq!(small.received(), 5);
    // Exactly 1 (the one extra liblcm lets through) when everything arrived before the
    // first handle; more only if handling overlapped the arrivals. Without liblcm's
    // capacity all 15 extra would reach the inbox.
    assert!(
        (1..15).contains(&small.overflowed()),
        "overflowed {}",
        small.overflowed()
    );
    assert_eq!(default.overflowed(), 0);
    assert_eq!(default.dropped(), 0);
}

#[test]
fn full_inbox_drops_the_newest() {
    // memq ignores liblcm's queue capacity, so this exercises the inbox's own.
    let mut lcm = memq();
    let inbox = lcm
        .subscribe_with_capacity::<Ping>("OVERFLOW", 3)
        .expect("subscribe");
    for seq in 0..5 {
        lcm.publish("OVERFLOW", &ping(seq)).expect("publish");
    }
    assert_eq!(lcm.drain().expect("drain"), 5);
    assert_eq!((inbox.received(), inbox.overflowed()), (3, 2));
    let (latest, skipped) = inbox.pop_latest().expect("latest");
    assert_eq!((latest.seq, skipped), (2, 2), "the first 3 were kept");
    assert!(inbox.is_empty());
    // Once there is room again, new messages are queued.
    lcm.publish("OVERFLOW", &ping(5)).expect("publish");
    assert_eq!(lcm.wait_for(&inbox, WAIT).expect("wait_for"), Some(ping(5)));
}

#[test]
fn capacity_zero_is_unbounded() {
    let mut lcm = memq();
    let inbox = lcm
        .subscribe_with_capacity::<Ping>("UNBOUNDED", 0)
        .expect("subscribe");
    for seq in 0..100 {
        lcm.publish("UNBOUNDED", &ping(seq)).expect("publish");
    }
    assert_eq!(lcm.drain().expect("drain"), 100);
    assert_eq!((inbox.len(), inbox.overflowed()), (100, 0));
}

#[test]
fn exact_subscription_is_not_a_regex() {
    let mut lcm = lcm();
    let exact = lcm.subscribe_raw("A.B").expect("subscribe");
    let pattern = lcm.subscribe_raw_pattern("A.B", 30).expect("subscribe");
    lcm.publish_raw("AxB", b"1").expect("publish");
    lcm.publish_raw("A.B", b"2").expect("publish");
    assert_eq!(handle_until(&mut lcm, &pattern, 2), 2);
    lcm.drain().expect("drain");
    let exact_got: Vec<Vec<u8>> = std::iter::from_fn(|| exact.pop()).map(|m| m.data).collect();
    assert_eq!(exact_got, vec![b"2".to_vec()]);
    let chans: Vec<String> = std::iter::from_fn(|| pattern.pop())
        .map(|m| m.channel)
        .collect();
    assert_eq!(chans, vec!["AxB".to_string(), "A.B".to_string()]);
}

#[test]
fn pattern_subscription_sees_matching_channels_only() {
    let mut lcm = lcm();
    let inbox = lcm
        .subscribe_pattern::<Ping>("T_[AB]", 30)
        .expect("subscribe");
    lcm.publish("T_A", &ping(1)).expect("publish");
    lcm.publish("U_C", &ping(2)).expect("publish");
    lcm.publish("T_B", &ping(3)).expect("publish");
    assert_eq!(handle_until(&mut lcm, &inbox, 2), 2);
    settle();
    lcm.drain().expect("drain");
    let got: Vec<(String, i32)> = std::iter::from_fn(|| inbox.pop_received())
        .map(|r| (r.channel, r.msg.seq))
        .collect();
    assert_eq!(got, vec![("T_A".to_string(), 1), ("T_B".to_string(), 3)]);
}

#[test]
fn invalid_pattern_is_a_subscribe_error() {
    let mut lcm = lcm();
    assert!(matches!(
        lcm.subscribe_raw_pattern("(unclosed", 30),
        Err(LcmError::Subscribe { .. })
    ));
}

#[test]
fn wait_for_times_out() {
    let mut lcm = lcm();
    let inbox = lcm.subscribe::<Ping>("SILENT").expect("subscribe");
    let start = Instant::now();
    let got = lcm
        .wait_for(&inbox, Duration::from_millis(200))
        .expect("wait_for");
    let took = start.elapsed();
    assert_eq!(got, None);
    assert!(
        took >= Duration::from_millis(190) && took < Duration::from_secs(3),
        "took {took:?}"
    );
}

#[test]
fn unsubscribe_stops_delivery_and_keeps_the_queue() {
    let mut lcm = lcm();
    let inbox = lcm.subscribe::<Ping>("UNSUB").expect("subscribe");
    lcm.publish("UNSUB", &ping(1)).expect("publish");
    assert_eq!(handle_until(&mut lcm, &inbox, 1), 1);
    lcm.unsubscribe(&inbox).expect("unsubscribe");
    assert!(matches!(
        lcm.unsubscribe(&inbox),
        Err(LcmError::NotSubscribed { .. })
    ));
    lcm.publish("UNSUB", &ping(2)).expect("publish");
    settle();
    lcm.drain().expect("drain");
    assert_eq!(inbox.pop(), Some(ping(1)));
    assert_eq!(inbox.pop(), None, "nothing after unsubscribe");
}

#[test]
fn inbox_of_another_instance_is_rejected() {
    let mut a = lcm();
    let mut b = lcm();
    let inbox = a.subscribe_raw("MINE").expect("subscribe");
    assert!(matches!(
        b.unsubscribe(&inbox),
        Err(LcmError::NotSubscribed { .. })
    ));
    a.unsubscribe(&inbox).expect("unsubscribe");
}

#[test]
fn fileno_becomes_readable() {
    let mut lcm = lcm();
    let inbox = lcm.subscribe_raw("POLL").expect("subscribe");
    lcm.publish_raw("POLL", b"wake").expect("publish");
    let mut fds = [libc::pollfd {
        fd: lcm.fileno(),
        events: libc::POLLIN,
        revents: 0,
    }];
    // SAFETY: one valid pollfd, 5 s timeout.
    let n = unsafe { libc::poll(fds.as_mut_ptr(), 1, 5_000) };
    assert_eq!(n, 1, "fileno readable");
    assert!(lcm.handle_timeout(Duration::ZERO).expect("handle"));
    assert_eq!(inbox.pop().map(|m| m.data), Some(b"wake".to_vec()));
}

#[test]
fn inbox_outlives_its_lcm() {
    let mut lcm = lcm();
    let inbox = lcm.subscribe::<Ping>("OUTLIVE").expect("subscribe");
    lcm.publish("OUTLIVE", &ping(5)).expect("publish");
    assert_eq!(handle_until(&mut lcm, &inbox, 1), 1);
    drop(lcm);
    assert_eq!(inbox.pop(), Some(ping(5)));
}

#[test]
fn two_instances_on_one_port_see_each_other() {
    let url = common::unique_lcm_url();
    let publisher = Lcm::new(Some(&url)).expect("publisher");
    let mut subscriber = Lcm::new(Some(&url)).expect("subscriber");
    let inbox = subscriber.subscribe::<Ping>("CROSS").expect("subscribe");
    publisher.publish("CROSS", &ping(9)).expect("publish");
    let got = subscriber.wait_for(&inbox, WAIT).expect("wait_for");
    assert_eq!(got, Some(ping(9)));
}

#[test]
fn different_ports_are_isolated() {
    let publisher = lcm();
    let mut subscriber = lcm();
    let inbox = subscriber.subscribe::<Ping>("ISOLATED").expect("subscribe");
    publisher.publish("ISOLATED", &ping(1)).expect("publish");
    let got = subscriber
        .wait_for(&inbox, Duration::from_millis(300))
        .expect("wait_for");
    assert_eq!(got, None, "another port's traffic must not arrive");
}

/// `Lcm::new(None)` reads `LCM_DEFAULT_URL`: checked in a child run of this test binary,
/// so that setting the variable cannot race with the other tests' threads.
#[test]
fn none_uses_lcm_default_url() {
    const CHILD: &str = "MBMPC_TEST_ENV_CHILD";
    if std::env::var_os(CHILD).is_some() {
        let want = std::env::var("LCM_DEFAULT_URL").expect("set by the parent");
        let lcm = Lcm::new(None).expect("LCM from LCM_DEFAULT_URL");
        assert_eq!(lcm.url(), want);
        println!("CHILD OK {}", lcm.url());
        return;
    }
    let url = common::unique_lcm_url();
    let exe = std::env::current_exe().expect("current_exe");
    let mut cmd = std::process::Command::new(exe);
    cmd.args(["--exact", "none_uses_lcm_default_url", "--nocapture"])
        .env(CHILD, "1")
        .env("LCM_DEFAULT_URL", &url);
    let mut child = common::ChildGuard::spawn("env-child", cmd).expect("spawn");
    child.expect_success(WAIT).unwrap_or_else(|e| panic!("{e}"));
    assert!(
        child.log().contains(&format!("CHILD OK {url}")),
        "{}",
        child.log_report()
    );
    // And a URL without a port in the variable is rejected like an argument.
    let mut cmd = std::process::Command::new(std::env::current_exe().expect("current_exe"));
    cmd.args(["--exact", "none_uses_lcm_default_url"])
        .env(CHILD, "1")
        .env("LCM_DEFAULT_URL", "udpm://239.255.76.67?ttl=0");
    let mut child = common::ChildGuard::spawn("env-child-bad", cmd).expect("spawn");
    let status = child.wait_timeout(WAIT).expect("child exits");
    assert!(!status.success(), "{}", child.log_report());
    assert!(
        child.log().contains("must name its port"),
        "{}",
        child.log_report()
    );
}

#[test]
fn handle_until_waits_on_several_inboxes() {
    let mut lcm = lcm();
    let a = lcm.subscribe::<Ping>("MULTI_A").expect("subscribe");
    let b = lcm.subscribe::<Ping>("MULTI_B").expect("subscribe");
    lcm.publish("MULTI_B", &ping(2)).expect("publish");
    let got = lcm
        .handle_until(WAIT, || !a.is_empty() || !b.is_empty())
        .expect("handle_until");
    assert!(got);
    assert_eq!((a.pop(), b.pop_all()), (None, vec![ping(2)]));
    let start = Instant::now();
    let got = lcm
        .handle_until(Duration::from_millis(100), || !a.is_empty())
        .expect("handle_until");
    assert!(!got && start.elapsed() >= Duration::from_millis(95));
}

#[test]
fn huge_timeouts_do_not_overflow() {
    let mut lcm = memq();
    let inbox = lcm.subscribe::<Ping>("HUGE").expect("subscribe");
    lcm.publish("HUGE", &ping(1)).expect("publish");
    assert_eq!(
        lcm.wait_for(&inbox, Duration::MAX).expect("wait_for"),
        Some(ping(1))
    );
}

#[test]
fn a_runs_channel_pattern_takes_its_own_channels_only() {
    let cfg = |prefix: &str| mbmpc::config::LcmConfig {
        prefix: prefix.to_string(),
        ..Default::default()
    };
    let short = cfg("MBMPC_").channels();
    let long = cfg("MBMPC_S1_").channels();
    let mut lcm = memq();
    let inbox = lcm
        .subscribe_raw_pattern(&short.pattern(), 100)
        .expect("subscribe");
    for c in long.all().iter().chain(short.all().iter()) {
        lcm.publish_raw(c, b"x").expect("publish");
    }
    lcm.publish_raw("MBMPC_STATEX", b"x").expect("publish");
    lcm.drain().expect("drain");
    let got: Vec<String> = std::iter::from_fn(|| inbox.pop())
        .map(|m| m.channel)
        .collect();
    let want: Vec<String> = short.all().iter().map(|c| c.to_string()).collect();
    assert_eq!(
        got, want,
        "a longer prefix's channels, or a longer name, matched"
    );
}
