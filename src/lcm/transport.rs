//! Safe LCM transport over liblcm 1.3.1: publish typed or raw messages, and receive them
//! through queue-style subscriptions ([`Inbox`]) that a process loop polls.
//!
//! The C callback that liblcm calls from [`Lcm::handle_timeout`] only decodes the message
//! and pushes it into the subscription's inbox; it never calls back into user code, so
//! process loops keep their state in plain locals and no closure captures it. Messages
//! that fail to decode are dropped and counted ([`Inbox::dropped`]), never a panic.
//!
//! A process loop, in short:
//!
//! ```no_run
//! use std::time::Duration;
//! use mbmpc::lcm::Lcm;
//! use mbmpc::msg::{robot_command_t, robot_state_t};
//!
//! # fn main() -> Result<(), mbmpc::lcm::LcmError> {
//! // LCM_DEFAULT_URL if set, else udpm://239.255.76.67:7667?ttl=0.
//! let mut lcm = Lcm::new(None)?;
//! let states = lcm.subscribe::<robot_state_t>("MBMPC_STATE")?;
//! for _ in 0..100 {
//!     let Some(state) = lcm.wait_for(&states, Duration::from_millis(500))? else {
//!         eprintln!("no state within 500 ms ({} undecodable so far)", states.dropped());
//!         continue;
//!     };
//!     let command = robot_command_t { seq: state.seq, ..Default::default() };
//!     lcm.publish("MBMPC_COMMAND", &command)?;
//! }
//! # Ok(())
//! # }
//! ```
//!
//! Several inboxes: `lcm.handle_until(timeout, || !a.is_empty() || !b.is_empty())`, or
//! `poll` on [`Lcm::fileno`] and [`Lcm::drain`]; raw bytes: [`Lcm::subscribe_raw`].
//!
//! liblcm 1.3.1 facts this module works around or exposes:
//! - a `udpm://` URL must name its port, or creation fails its self test after 10 s; we
//!   reject such a URL up front ([`LcmError::Url`]);
//! - each subscription has a queue of messages received but not yet handled (default 30;
//!   when it is full liblcm drops the *newest*; measured: 1.3.1 admits capacity + 1);
//!   [`Lcm::subscribe_with_capacity`] sets it, and the inbox behind it has the same
//!   capacity and policy, so a loop that falls behind gets the first `capacity` messages;
//! - a channel given to `lcm_subscribe` is a GLib regular expression: [`Lcm::subscribe`]
//!   escapes it so that it matches the channel exactly, [`Lcm::subscribe_pattern`] does not;
//! - unsubscribing from inside a handler is not allowed; our handlers never call user code,
//!   so [`Lcm::unsubscribe`] (which needs `&mut Lcm`) can never run inside one.

use std::cell::RefCell;
use std::collections::{HashMap, VecDeque};
use std::ffi::{c_char, c_int, c_uint, c_void, CStr, CString};
use std::os::fd::RawFd;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::ptr::NonNull;
use std::rc::Rc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use super::ffi;
use super::message::{DecodeError, EncodeError, LcmMessage};

/// The URL used when none is given and `LCM_DEFAULT_URL` is not set: liblcm's default
/// group and port, with the multicast TTL spelled out as 0 (never leaves this machine).
pub const DEFAULT_URL: &str = "udpm://239.255.76.67:7667?ttl=0";

/// Environment variable that overrides [`DEFAULT_URL`] (the same one liblcm reads).
pub const URL_ENV: &str = "LCM_DEFAULT_URL";

/// liblcm 1.3.1's default subscription queue capacity, in messages.
pub const DEFAULT_QUEUE_CAPACITY: usize = 30;

/// Longest channel name liblcm accepts (`LCM_MAX_CHANNEL_NAME_LENGTH`), in bytes.
pub const MAX_CHANNEL_LEN: usize = 63;

/// [`Lcm::drain`] handles at most this many messages per call, so that a flood of
/// traffic cannot starve the caller's loop.
pub const DRAIN_LIMIT: usize = 10_000;

/// What went wrong in the transport. Every variant names the URL or channel involved.
#[derive(Debug, thiserror::Error)]
pub enum LcmError {
    /// The URL was rejected before it reached liblcm.
    #[error("LCM URL {url:?}: {why}")]
    Url { url: String, why: &'static str },
    /// `lcm_create` returned NULL (liblcm printed its reason on stderr).
    #[error(
        "could not create LCM for {url:?} (for udpm: is there a multicast route? \
         `ip route add 224.0.0.0/4 dev lo`, or run under scripts/netns-run.sh)"
    )]
    Create { url: String },
    /// A channel name liblcm cannot use (NUL byte, empty, or longer than 63 bytes).
    #[error("LCM channel {channel:?}: {why}")]
    Channel { channel: String, why: &'static str },
    /// The message could not be encoded (a count member disagrees with its array, ...).
    #[error("encoding {type_name} for channel {channel:?}: {source}")]
    Encode {
        channel: String,
        type_name: &'static str,
        #[source]
        source: EncodeError,
    },
    /// `lcm_publish` failed (or the message is larger than liblcm can send).
    #[error("publishing {len} bytes on channel {channel:?} via {url:?} failed")]
    Publish {
        channel: String,
        len: usize,
        url: String,
    },
    /// `lcm_subscribe` returned NULL (e.g. an invalid regular expression).
    #[error("subscribing to channel {channel:?} on {url:?} failed")]
    Subscribe { channel: String, url: String },
    /// The queue capacity does not fit liblcm's `int`.
    #[error("queue capacity {capacity} for channel {channel:?} is too large")]
    Capacity { channel: String, capacity: usize },
    /// The inbox does not belong to this `Lcm` (or was already unsubscribed).
    #[error("channel {channel:?}: not subscribed on this LCM instance")]
    NotSubscribed { channel: String },
    /// `lcm_unsubscribe` failed.
    #[error("unsubscribing from channel {channel:?} failed")]
    Unsubscribe { channel: String },
    /// `lcm_handle_timeout` reported an error.
    #[error("handling LCM messages on {url:?} failed (lcm_handle_timeout returned {code})")]
    Handle { url: String, code: i32 },
}

/// A message received on a raw subscription: the channel it came on and its bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawMessage {
    pub channel: String,
    pub data: Vec<u8>,
    /// When liblcm received it, microseconds since the Unix epoch.
    pub recv_utime: i64,
}

/// A decoded message with where and when it arrived.
#[derive(Debug, Clone, PartialEq)]
pub struct Received<T> {
    pub msg: T,
    /// The channel it arrived on (useful for pattern subscriptions).
    pub channel: String,
    /// When liblcm received it, microseconds since the Unix epoch.
    pub recv_utime: i64,
}

/// Shared state of one subscription: the queue the C callback fills and its counters.
struct InboxState<T> {
    queue: VecDeque<Received<T>>,
    /// Inbox capacity in messages; 0 means unbounded.
    capacity: usize,
    dropped: u64,
    overflowed: u64,
    received: u64,
    last_error: Option<DecodeError>,
}

impl<T> InboxState<T> {
    fn push(&mut self, r: Received<T>) {
        // Same policy as liblcm's queue in front of us: when full, the newest is dropped.
        if self.capacity > 0 && self.queue.len() >= self.capacity {
            self.overflowed += 1;
            return;
        }
        self.received += 1;
        self.queue.push_back(r);
    }
}

/// The receiving end of one subscription: a FIFO of decoded messages, filled while
/// [`Lcm::handle_timeout`], [`Lcm::drain`] or [`Lcm::wait_for`] run.
///
/// Cloning is cheap (a reference count); all clones see the same queue. An inbox stays
/// readable after [`Lcm::unsubscribe`] or after its `Lcm` is dropped; it just stops
/// filling.
pub struct Inbox<T> {
    id: u64,
    /// The `Lcm::instance` that owns the subscription.
    owner: u64,
    channel: Rc<str>,
    state: Rc<RefCell<InboxState<T>>>,
}

impl<T> Clone for Inbox<T> {
    fn clone(&self) -> Self {
        Self {
            id: self.id,
            owner: self.owner,
            channel: Rc::clone(&self.channel),
            state: Rc::clone(&self.state),
        }
    }
}

impl<T> std::fmt::Debug for Inbox<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = self.state.borrow();
        f.debug_struct("Inbox")
            .field("channel", &self.channel)
            .field("queued", &s.queue.len())
            .field("received", &s.received)
            .field("dropped", &s.dropped)
            .field("overflowed", &s.overflowed)
            .finish()
    }
}

impl<T> Inbox<T> {
    /// The oldest queued message, if any.
    pub fn pop(&self) -> Option<T> {
        self.pop_received().map(|r| r.msg)
    }

    /// The oldest queued message with its channel and receive time.
    pub fn pop_received(&self) -> Option<Received<T>> {
        self.state.borrow_mut().queue.pop_front()
    }

    /// The newest queued message; the older ones are discarded. Returns the message and
    /// how many older ones were discarded (for loops that only want the latest state).
    pub fn pop_latest(&self) -> Option<(T, usize)> {
        let mut s = self.state.borrow_mut();
        let latest = s.queue.pop_back()?;
        let skipped = s.queue.len();
        s.queue.clear();
        Some((latest.msg, skipped))
    }

    /// Queued messages.
    pub fn len(&self) -> usize {
        self.state.borrow().queue.len()
    }

    /// True if no message is queued.
    pub fn is_empty(&self) -> bool {
        self.state.borrow().queue.is_empty()
    }

    /// Discards every queued message; returns how many there were.
    pub fn clear(&self) -> usize {
        let mut s = self.state.borrow_mut();
        let n = s.queue.len();
        s.queue.clear();
        n
    }

    /// Messages on this subscription that failed to decode (dropped) so far.
    pub fn dropped(&self) -> u64 {
        self.state.borrow().dropped
    }

    /// The most recent decode failure, for a log line.
    pub fn last_decode_error(&self) -> Option<DecodeError> {
        self.state.borrow().last_error.clone()
    }

    /// Messages decoded and queued so far.
    pub fn received(&self) -> u64 {
        self.state.borrow().received
    }

    /// Messages decoded but discarded because the inbox was full (the newest is dropped,
    /// like liblcm's queue in front of it does). What liblcm itself drops never reaches
    /// us and is not counted; as 1.3.1 lets capacity + 1 through its queue, a nonzero
    /// count here usually means liblcm dropped some too.
    pub fn overflowed(&self) -> u64 {
        self.state.borrow().overflowed
    }

    /// Pops every queued message, oldest first.
    pub fn pop_all(&self) -> Vec<T> {
        self.state
            .borrow_mut()
            .queue
            .drain(..)
            .map(|r| r.msg)
            .collect()
    }

    /// The channel (or pattern) this inbox was subscribed with.
    pub fn channel(&self) -> &str {
        &self.channel
    }
}

/// What liblcm's callback reaches through `user_data`: decodes and queues one message.
type Sink = dyn FnMut(&str, &[u8], i64);

/// One live subscription, owned by its `Lcm`.
struct Subscription {
    raw: NonNull<ffi::lcm_subscription_t>,
    /// Box::into_raw of a `Box<Box<Sink>>`, freed after the subscription is gone.
    sink: *mut Box<Sink>,
    channel: Rc<str>,
}

/// Frees a sink created by `Box::into_raw`.
///
/// # Safety
/// `sink` must come from `Box::into_raw(Box<Box<Sink>>)` and no longer be registered with
/// liblcm.
unsafe fn free_sink(sink: *mut Box<Sink>) {
    drop(unsafe { Box::from_raw(sink) });
}

/// The C handler liblcm calls from `lcm_handle`. It only forwards to the sink and never
/// lets a panic unwind into C.
unsafe extern "C" fn on_message(
    rbuf: *const ffi::lcm_recv_buf_t,
    channel: *const c_char,
    user_data: *mut c_void,
) {
    let _ = catch_unwind(AssertUnwindSafe(|| {
        if rbuf.is_null() || user_data.is_null() {
            return;
        }
        // SAFETY: liblcm passes a valid receive buffer for the duration of the call, and
        // user_data is the sink registered with this subscription, alive until after
        // lcm_unsubscribe/lcm_destroy; handlers run one at a time on the handling thread.
        let rbuf = unsafe { &*rbuf };
        let sink = unsafe { &mut *(user_data as *mut Box<Sink>) };
        let data: &[u8] = if rbuf.data.is_null() || rbuf.data_size == 0 {
            &[]
        } else {
            // SAFETY: liblcm guarantees data_size readable bytes at data.
            unsafe { std::slice::from_raw_parts(rbuf.data as *const u8, rbuf.data_size as usize) }
        };
        let channel = if channel.is_null() {
            std::borrow::Cow::Borrowed("")
        } else {
            // SAFETY: liblcm passes a NUL-terminated channel name.
            unsafe { CStr::from_ptr(channel) }.to_string_lossy()
        };
        sink(&channel, data, rbuf.recv_utime);
    }));
}

/// Distinguishes `Lcm` instances (a freed `lcm_t` address can be reused).
static NEXT_INSTANCE: AtomicU64 = AtomicU64::new(0);

/// An LCM instance (one `lcm_t`). Not `Send`: use it from the thread that created it.
pub struct Lcm {
    raw: NonNull<ffi::lcm_t>,
    instance: u64,
    url: String,
    subs: HashMap<u64, Subscription>,
    next_id: u64,
    scratch: RefCell<Vec<u8>>,
}

impl std::fmt::Debug for Lcm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Lcm")
            .field("url", &self.url)
            .field("subscriptions", &self.subs.len())
            .finish()
    }
}

/// Resolves the URL to use: the argument, else `LCM_DEFAULT_URL`, else [`DEFAULT_URL`].
pub fn resolve_url(url: Option<&str>) -> String {
    match url {
        Some(u) => u.to_string(),
        None => match std::env::var(URL_ENV) {
            Ok(u) if !u.trim().is_empty() => u,
            _ => DEFAULT_URL.to_string(),
        },
    }
}

/// Checks what liblcm 1.3.1 would otherwise fail on slowly or obscurely.
pub fn validate_url(url: &str) -> Result<(), LcmError> {
    let bad = |why| {
        Err(LcmError::Url {
            url: url.to_string(),
            why,
        })
    };
    if url.is_empty() {
        return bad("empty URL");
    }
    if url.contains('\0') {
        return bad("contains a NUL byte");
    }
    let Some((provider, rest)) = url.split_once("://") else {
        return bad("expected provider://network?options, e.g. udpm://239.255.76.67:7667?ttl=0");
    };
    if provider == "udpm" {
        let network = rest.split('?').next().unwrap_or("");
        let Some((addr, port)) = network.rsplit_once(':') else {
            return bad("a udpm URL must name its port (liblcm 1.3.1), e.g. udpm://239.255.76.67:7667?ttl=0");
        };
        if addr.is_empty() {
            return bad(
                "a udpm URL must name its multicast group, e.g. udpm://239.255.76.67:7667?ttl=0",
            );
        }
        match port.parse::<u16>() {
            Ok(p) if p > 0 => {}
            _ => return bad("the udpm port must be a number in 1..=65535"),
        }
    }
    Ok(())
}

fn channel_cstring(channel: &str) -> Result<CString, LcmError> {
    let bad = |why| LcmError::Channel {
        channel: channel.to_string(),
        why,
    };
    if channel.is_empty() {
        return Err(bad("empty channel name"));
    }
    if channel.len() > MAX_CHANNEL_LEN {
        return Err(bad("longer than 63 bytes (liblcm's limit)"));
    }
    CString::new(channel).map_err(|_| bad("contains a NUL byte"))
}

/// Escapes a channel name so that liblcm's GLib regex matches it literally.
/// Escapes a channel name for use inside an LCM (GLib) channel regex.
pub fn escape_channel(channel: &str) -> String {
    let mut out = String::with_capacity(channel.len() * 2);
    for c in channel.chars() {
        if c.is_ascii() && !c.is_ascii_alphanumeric() && c != '_' {
            out.push('\\');
        }
        out.push(c);
    }
    out
}

/// A duration as whole milliseconds for liblcm, rounded up, clamped to `c_int`.
fn timeout_ms(timeout: Duration) -> c_int {
    let ms = timeout.as_micros().div_ceil(1000);
    ms.min(c_int::MAX as u128) as c_int
}

impl Lcm {
    /// Creates an LCM instance on `url`; `None` uses `LCM_DEFAULT_URL` if set, else
    /// [`DEFAULT_URL`]. A `udpm://` URL must name its port.
    pub fn new(url: Option<&str>) -> Result<Lcm, LcmError> {
        let url = resolve_url(url);
        validate_url(&url)?;
        let c_url = CString::new(url.as_str()).map_err(|_| LcmError::Url {
            url: url.clone(),
            why: "contains a NUL byte",
        })?;
        // SAFETY: c_url is a valid NUL-terminated string for the duration of the call.
        let raw = unsafe { ffi::lcm_create(c_url.as_ptr()) };
        let raw = NonNull::new(raw).ok_or_else(|| LcmError::Create { url: url.clone() })?;
        Ok(Lcm {
            raw,
            instance: NEXT_INSTANCE.fetch_add(1, Ordering::Relaxed),
            url,
            subs: HashMap::new(),
            next_id: 0,
            scratch: RefCell::new(Vec::new()),
        })
    }

    /// The URL this instance was created with.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Encodes `msg` and publishes it on `channel`.
    pub fn publish<M: LcmMessage>(&self, channel: &str, msg: &M) -> Result<(), LcmError> {
        let mut fresh = Vec::new();
        let mut guard = self.scratch.try_borrow_mut();
        let buf = match guard.as_mut() {
            Ok(b) => &mut **b,
            Err(_) => &mut fresh,
        };
        buf.clear();
        msg.encode_into(buf).map_err(|source| LcmError::Encode {
            channel: channel.to_string(),
            type_name: M::TYPE_NAME,
            source,
        })?;
        self.publish_raw(channel, buf)
    }

    /// Publishes already-encoded bytes on `channel`.
    pub fn publish_raw(&self, channel: &str, data: &[u8]) -> Result<(), LcmError> {
        let c_channel = channel_cstring(channel)?;
        let err = || LcmError::Publish {
            channel: channel.to_string(),
            len: data.len(),
            url: self.url.clone(),
        };
        let len = c_uint::try_from(data.len()).map_err(|_| err())?;
        // SAFETY: raw is a live lcm_t; channel and data are valid for the call; liblcm
        // copies the data before returning.
        let rc = unsafe {
            ffi::lcm_publish(
                self.raw.as_ptr(),
                c_channel.as_ptr(),
                data.as_ptr() as *const c_void,
                len,
            )
        };
        if rc != 0 {
            return Err(err());
        }
        Ok(())
    }

    /// Subscribes to exactly `channel`, decoding each message as `M`, with liblcm's
    /// default queue capacity ([`DEFAULT_QUEUE_CAPACITY`]).
    pub fn subscribe<M: LcmMessage + 'static>(
        &mut self,
        channel: &str,
    ) -> Result<Inbox<M>, LcmError> {
        self.subscribe_with_capacity(channel, DEFAULT_QUEUE_CAPACITY)
    }

    /// Subscribes to exactly `channel` with a queue of `capacity` messages (0: unbounded).
    /// The capacity applies both to liblcm's queue of received-but-unhandled messages
    /// and to the inbox; both drop the newest message when full, so a loop that falls
    /// behind sees the first `capacity` messages (and [`Inbox::overflowed`] counts).
    pub fn subscribe_with_capacity<M: LcmMessage + 'static>(
        &mut self,
        channel: &str,
        capacity: usize,
    ) -> Result<Inbox<M>, LcmError> {
        channel_cstring(channel)?;
        self.subscribe_decoded(channel, &escape_channel(channel), capacity, M::decode)
    }

    /// Subscribes to every channel matching `pattern`, a GLib (PCRE) regular expression
    /// implicitly anchored at both ends, e.g. `"MBMPC_.*"`.
    pub fn subscribe_pattern<M: LcmMessage + 'static>(
        &mut self,
        pattern: &str,
        capacity: usize,
    ) -> Result<Inbox<M>, LcmError> {
        self.subscribe_decoded(pattern, pattern, capacity, M::decode)
    }

    /// Subscribes to exactly `channel` without decoding (default capacity).
    pub fn subscribe_raw(&mut self, channel: &str) -> Result<Inbox<RawMessage>, LcmError> {
        channel_cstring(channel)?;
        self.subscribe_raw_pattern(&escape_channel(channel), DEFAULT_QUEUE_CAPACITY)
    }

    /// Subscribes to every channel matching the regular expression `pattern` without
    /// decoding, e.g. `".*"` for everything.
    pub fn subscribe_raw_pattern(
        &mut self,
        pattern: &str,
        capacity: usize,
    ) -> Result<Inbox<RawMessage>, LcmError> {
        self.subscribe_inner(pattern, pattern, capacity, |state, channel, data, t| {
            state.push(Received {
                msg: RawMessage {
                    channel: channel.to_string(),
                    data: data.to_vec(),
                    recv_utime: t,
                },
                channel: channel.to_string(),
                recv_utime: t,
            });
        })
    }

    fn subscribe_decoded<T: 'static>(
        &mut self,
        label: &str,
        pattern: &str,
        capacity: usize,
        decode: fn(&[u8]) -> Result<T, DecodeError>,
    ) -> Result<Inbox<T>, LcmError> {
        self.subscribe_inner(label, pattern, capacity, move |state, channel, data, t| {
            // A decoder must not panic; if one ever does, the message counts as dropped.
            let decoded = catch_unwind(|| decode(data)).unwrap_or_else(|_| {
                Err(DecodeError::Invalid {
                    field: "<message>",
                    why: "the decoder panicked".to_string(),
                })
            });
            match decoded {
                Ok(msg) => state.push(Received {
                    msg,
                    channel: channel.to_string(),
                    recv_utime: t,
                }),
                Err(e) => {
                    state.dropped += 1;
                    state.last_error = Some(e);
                }
            }
        })
    }

    fn subscribe_inner<T: 'static>(
        &mut self,
        label: &str,
        pattern: &str,
        capacity: usize,
        mut deliver: impl FnMut(&mut InboxState<T>, &str, &[u8], i64) + 'static,
    ) -> Result<Inbox<T>, LcmError> {
        let c_capacity = c_int::try_from(capacity).map_err(|_| LcmError::Capacity {
            channel: label.to_string(),
            capacity,
        })?;
        let c_pattern = CString::new(pattern).map_err(|_| LcmError::Channel {
            channel: label.to_string(),
            why: "contains a NUL byte",
        })?;
        let state = Rc::new(RefCell::new(InboxState {
            queue: VecDeque::new(),
            capacity,
            dropped: 0,
            overflowed: 0,
            received: 0,
            last_error: None,
        }));
        let sink_state = Rc::clone(&state);
        let sink: Box<Sink> = Box::new(move |channel: &str, data: &[u8], t: i64| {
            // Handlers run inside handle_timeout, which needs `&mut Lcm`, while every
            // Inbox method returns before that; the borrow cannot fail, but if it ever
            // did the message is dropped rather than panicking.
            if let Ok(mut s) = sink_state.try_borrow_mut() {
                deliver(&mut s, channel, data, t);
            }
        });
        let sink: *mut Box<Sink> = Box::into_raw(Box::new(sink));
        // SAFETY: raw is a live lcm_t; c_pattern is valid for the call (liblcm copies
        // it); sink stays alive until after lcm_unsubscribe or lcm_destroy.
        let raw_sub = unsafe {
            ffi::lcm_subscribe(
                self.raw.as_ptr(),
                c_pattern.as_ptr(),
                Some(on_message),
                sink as *mut c_void,
            )
        };
        let Some(raw_sub) = NonNull::new(raw_sub) else {
            // SAFETY: the sink was never registered.
            unsafe { free_sink(sink) };
            return Err(LcmError::Subscribe {
                channel: label.to_string(),
                url: self.url.clone(),
            });
        };
        // SAFETY: raw_sub is the subscription just returned by lcm_subscribe.
        unsafe { ffi::lcm_subscription_set_queue_capacity(raw_sub.as_ptr(), c_capacity) };
        let id = self.next_id;
        self.next_id += 1;
        let channel: Rc<str> = Rc::from(label);
        self.subs.insert(
            id,
            Subscription {
                raw: raw_sub,
                sink,
                channel: Rc::clone(&channel),
            },
        );
        Ok(Inbox {
            id,
            owner: self.instance,
            channel,
            state,
        })
    }

    /// Ends a subscription. Its inbox keeps the messages already queued.
    pub fn unsubscribe<T>(&mut self, inbox: &Inbox<T>) -> Result<(), LcmError> {
        let not_subscribed = || LcmError::NotSubscribed {
            channel: inbox.channel.to_string(),
        };
        if inbox.owner != self.instance {
            return Err(not_subscribed());
        }
        let sub = self.subs.remove(&inbox.id).ok_or_else(not_subscribed)?;
        // SAFETY: raw and sub.raw are live; we are not inside a handler (handlers never
        // call user code, and this method needs `&mut self`).
        let rc = unsafe { ffi::lcm_unsubscribe(self.raw.as_ptr(), sub.raw.as_ptr()) };
        // SAFETY: the subscription is gone (or liblcm never knew it), so the sink is free.
        unsafe { free_sink(sub.sink) };
        if rc != 0 {
            return Err(LcmError::Unsubscribe {
                channel: sub.channel.to_string(),
            });
        }
        Ok(())
    }

    /// Waits up to `timeout` (rounded up to whole milliseconds) for one incoming message
    /// and handles it into its inboxes. Returns true if a message was handled.
    pub fn handle_timeout(&mut self, timeout: Duration) -> Result<bool, LcmError> {
        // SAFETY: raw is a live lcm_t; our handlers do not re-enter liblcm.
        let rc = unsafe { ffi::lcm_handle_timeout(self.raw.as_ptr(), timeout_ms(timeout)) };
        if rc < 0 && std::io::Error::last_os_error().raw_os_error() == Some(libc::EINTR) {
            // A signal interrupted the wait (e.g. SIGINT for a clean stop): nothing handled.
            return Ok(false);
        }
        if rc < 0 {
            return Err(LcmError::Handle {
                url: self.url.clone(),
                code: rc,
            });
        }
        Ok(rc > 0)
    }

    /// Handles every message already received, without waiting; returns how many
    /// (at most [`DRAIN_LIMIT`]).
    pub fn drain(&mut self) -> Result<usize, LcmError> {
        let mut n = 0;
        while n < DRAIN_LIMIT && self.handle_timeout(Duration::ZERO)? {
            n += 1;
        }
        Ok(n)
    }

    /// Handles messages until `done()` holds or `timeout` has passed; returns whether
    /// `done()` held. `done` is checked before waiting, after each message and once more
    /// after a final non-blocking drain at the deadline. For loops that wait on several
    /// inboxes: `lcm.handle_until(t, || !state.is_empty() || !episode.is_empty())`.
    pub fn handle_until(
        &mut self,
        timeout: Duration,
        mut done: impl FnMut() -> bool,
    ) -> Result<bool, LcmError> {
        // A timeout too large for an Instant means: no deadline.
        let deadline = Instant::now().checked_add(timeout);
        loop {
            if done() {
                return Ok(true);
            }
            let left = match deadline {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => Duration::from_secs(3600),
            };
            if left.is_zero() {
                // One last non-blocking look: a message may have arrived meanwhile.
                self.drain()?;
                return Ok(done());
            }
            self.handle_timeout(left)?;
        }
    }

    /// Handles messages until `inbox` has one or `timeout` has passed; pops and returns
    /// that message (the oldest queued one), or `None` on timeout.
    pub fn wait_for<T>(
        &mut self,
        inbox: &Inbox<T>,
        timeout: Duration,
    ) -> Result<Option<T>, LcmError> {
        self.handle_until(timeout, || !inbox.is_empty())?;
        Ok(inbox.pop())
    }

    /// A file descriptor that becomes readable when a message is waiting, for `poll`.
    pub fn fileno(&self) -> RawFd {
        // SAFETY: raw is a live lcm_t.
        unsafe { ffi::lcm_get_fileno(self.raw.as_ptr()) }
    }
}

impl Drop for Lcm {
    fn drop(&mut self) {
        // SAFETY: raw is a live lcm_t that we own; lcm_destroy frees its subscriptions,
        // after which no handler can run and the sinks can be freed.
        unsafe { ffi::lcm_destroy(self.raw.as_ptr()) };
        for (_, sub) in self.subs.drain() {
            // SAFETY: the lcm_t and with it the subscription are gone.
            unsafe { free_sink(sub.sink) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn udpm_url_without_port_is_rejected() {
        for url in [
            "udpm://239.255.76.67",
            "udpm://239.255.76.67?ttl=0",
            "udpm://",
            "udpm://:7667",
            "udpm://239.255.76.67:0?ttl=0",
            "udpm://239.255.76.67:http",
            "239.255.76.67:7667",
            "",
        ] {
            assert!(
                matches!(validate_url(url), Err(LcmError::Url { .. })),
                "{url:?} accepted"
            );
        }
        for url in [DEFAULT_URL, "udpm://239.255.76.67:17667", "memq://"] {
            assert!(validate_url(url).is_ok(), "{url:?} rejected");
        }
    }

    #[test]
    fn channels_are_escaped_for_the_regex() {
        assert_eq!(escape_channel("MBMPC_STATE"), "MBMPC_STATE");
        assert_eq!(escape_channel("a.b-c"), "a\\.b\\-c");
        assert_eq!(escape_channel("x*"), "x\\*");
    }

    #[test]
    fn timeouts_round_up_and_clamp() {
        assert_eq!(timeout_ms(Duration::ZERO), 0);
        assert_eq!(timeout_ms(Duration::from_micros(1)), 1);
        assert_eq!(timeout_ms(Duration::from_millis(20)), 20);
        assert_eq!(timeout_ms(Duration::from_secs(u64::MAX)), c_int::MAX);
    }
}
