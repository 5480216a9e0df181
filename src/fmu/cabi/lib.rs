//! `libmbmpc_fmu.so`: the C ABI of the mbmpc FMUs, one shim per FMI version
//! (`fmi2.rs`, `fmi3.rs`) over the FMI-independent core in `mbmpc::fmu`. The same
//! library serves the controller and the plant FMU, as FMI 2.0 and 3.0: the manifest in
//! the FMU's resources says which it is. Built as a Cargo example (`cargo build --example
//! mbmpc_fmu`), so that the normal build does not link a second copy of the crate.
//!
//! Every exported function runs inside [`std::panic::catch_unwind`] (nothing unwinds into
//! the master), checks its pointers (NULL, and instance and FMU-state pointers against
//! the live ones this library handed out), and answers a call out of order with `Error`
//! and a message through the master's logger.
//!
//! # Safety
//! The exported functions are `unsafe extern "C"`: their contract is the FMI standard's
//! (arrays of the given lengths, strings NUL-terminated). Pointers that can be checked
//! are checked.
#![allow(clippy::missing_safety_doc)]

mod fmi2;
mod fmi3;

use std::collections::HashSet;
use std::ffi::{c_char, c_int, c_void, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Mutex;

use mbmpc::fmu::instance::{Instance, Saved, Status};
use mbmpc::fmu::vars::Value;

/// What an FMI instance pointer points to.
pub(crate) struct Handle {
    pub inst: Instance,
    /// Strings handed out by the last get-string call (valid until the next call).
    pub strings: Vec<CString>,
}

static LIVE: Mutex<Option<HashSet<usize>>> = Mutex::new(None);
static STATES: Mutex<Option<HashSet<usize>>> = Mutex::new(None);

fn registry(
    m: &Mutex<Option<HashSet<usize>>>,
    f: impl FnOnce(&mut HashSet<usize>) -> bool,
) -> bool {
    let mut g = m.lock().unwrap_or_else(|e| e.into_inner());
    f(g.get_or_insert_with(HashSet::new))
}

/// Hands out an instance pointer.
pub(crate) fn register(inst: Instance) -> *mut c_void {
    let p = Box::into_raw(Box::new(Handle {
        inst,
        strings: Vec::new(),
    }));
    registry(&LIVE, |s| s.insert(p as usize));
    p.cast()
}

/// Frees an instance pointer (a pointer this library did not hand out is ignored).
pub(crate) fn free(p: *mut c_void) {
    if p.is_null() || !registry(&LIVE, |s| s.remove(&(p as usize))) {
        return;
    }
    let _ = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: the pointer came from `register` and was live until just now.
        drop(unsafe { Box::from_raw(p.cast::<Handle>()) });
    }));
}

/// Runs `f` on a checked instance, catching panics.
pub(crate) fn with(p: *mut c_void, func: &str, f: impl FnOnce(&mut Handle) -> Status) -> c_int {
    if p.is_null() || !registry(&LIVE, |s| s.contains(&(p as usize))) {
        eprintln!("{func}: not an instance of this FMU ({p:?})");
        return Status::Error as c_int;
    }
    let h = p.cast::<Handle>();
    // SAFETY: a live pointer from `register`; FMI forbids concurrent calls on one instance.
    match catch_unwind(AssertUnwindSafe(|| f(unsafe { &mut *h }))) {
        Ok(s) => s as c_int,
        Err(panic) => {
            let what = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            let _ = catch_unwind(AssertUnwindSafe(|| {
                // SAFETY: as above; the panicking closure's borrow has ended.
                unsafe { &*h }
                    .inst
                    .error(func, &format!("internal error (panic: {what})"))
            }));
            Status::Error as c_int
        }
    }
}

/// Runs a function that has no instance (instantiate), catching panics.
pub(crate) fn guard<T>(fallback: T, f: impl FnOnce() -> T) -> T {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or(fallback)
}

/// A NUL-terminated string, or None for NULL / not UTF-8.
pub(crate) unsafe fn string(p: *const c_char) -> Option<String> {
    if p.is_null() {
        return None;
    }
    CStr::from_ptr(p).to_str().ok().map(str::to_string)
}

/// An array of `n` elements (empty for n = 0 whatever the pointer).
pub(crate) unsafe fn slice<'a, T>(p: *const T, n: usize) -> Option<&'a [T]> {
    match (n, p.is_null()) {
        (0, _) => Some(&[]),
        (_, true) => None,
        _ => Some(std::slice::from_raw_parts(p, n)),
    }
}

pub(crate) unsafe fn slice_mut<'a, T>(p: *mut T, n: usize) -> Option<&'a mut [T]> {
    match (n, p.is_null()) {
        (0, _) => Some(&mut []),
        (_, true) => None,
        _ => Some(std::slice::from_raw_parts_mut(p, n)),
    }
}

/// Gets `vrs` into `out` through `conv`.
pub(crate) fn get_many<T>(
    h: &mut Handle,
    func: &str,
    vrs: Option<&[u32]>,
    out: Option<&mut [T]>,
    proto: Value,
    conv: impl Fn(Value, &mut Handle) -> T,
) -> Status {
    let (Some(vrs), Some(out)) = (vrs, out) else {
        return h.inst.error(func, "NULL array");
    };
    if vrs.len() != out.len() {
        return h.inst.error(
            func,
            "every variable is a scalar: nValues must equal nValueReferences",
        );
    }
    if vrs.is_empty() {
        return Status::Ok;
    }
    let mut got = Vec::with_capacity(vrs.len());
    for &vr in vrs {
        match h.inst.get(func, vr, &proto) {
            Ok(v) => got.push(v),
            Err(s) => return s,
        }
    }
    h.strings.clear();
    for (o, v) in out.iter_mut().zip(got) {
        *o = conv(v, h);
    }
    Status::Ok
}

/// Sets `vrs` from `vals` through `conv`.
pub(crate) fn set_many<T>(
    h: &mut Handle,
    func: &str,
    vrs: Option<&[u32]>,
    vals: Option<&[T]>,
    conv: impl Fn(&T) -> Option<Value>,
) -> Status {
    let (Some(vrs), Some(vals)) = (vrs, vals) else {
        return h.inst.error(func, "NULL array");
    };
    if vrs.len() != vals.len() {
        return h.inst.error(
            func,
            "every variable is a scalar: nValues must equal nValueReferences",
        );
    }
    for (&vr, v) in vrs.iter().zip(vals) {
        let Some(v) = conv(v) else {
            return h
                .inst
                .error(func, &format!("bad value for value reference {vr}"));
        };
        let s = h.inst.set(func, vr, v);
        if s != Status::Ok {
            return s;
        }
    }
    Status::Ok
}

pub(crate) fn real(v: Value, _: &mut Handle) -> f64 {
    match v {
        Value::Real(x) => x,
        _ => f64::NAN,
    }
}

pub(crate) fn integer(v: Value, _: &mut Handle) -> i32 {
    match v {
        Value::Integer(i) => i,
        _ => 0,
    }
}

pub(crate) fn c_string(v: Value, h: &mut Handle) -> *const c_char {
    let s = match v {
        Value::String(s) => s,
        _ => String::new(),
    };
    let c = CString::new(s.replace('\0', " ")).unwrap_or_default();
    let p = c.as_ptr();
    h.strings.push(c);
    p
}

pub(crate) unsafe fn value_string(p: &*const c_char) -> Option<Value> {
    string(*p).map(Value::String)
}

// FMU states: boxed `Saved`, checked against the live ones.

pub(crate) fn state_new(s: Saved) -> *mut c_void {
    let p = Box::into_raw(Box::new(s));
    registry(&STATES, |set| set.insert(p as usize));
    p.cast()
}

pub(crate) fn state_ref<'a>(p: *mut c_void) -> Option<&'a mut Saved> {
    if p.is_null() || !registry(&STATES, |s| s.contains(&(p as usize))) {
        return None;
    }
    // SAFETY: a live pointer from `state_new`.
    Some(unsafe { &mut *p.cast::<Saved>() })
}

pub(crate) fn state_free(p: *mut c_void) -> bool {
    if p.is_null() || !registry(&STATES, |s| s.remove(&(p as usize))) {
        return false;
    }
    // SAFETY: the pointer came from `state_new` and was live until just now.
    drop(unsafe { Box::from_raw(p.cast::<Saved>()) });
    true
}

/// fmiGetFMUstate: into `*state` (reusing a state given back, else a new one).
pub(crate) fn get_state(h: &mut Handle, func: &str, state: *mut *mut c_void) -> Status {
    if state.is_null() {
        return h.inst.error(func, "NULL FMUstate pointer");
    }
    if !h.inst.can_save() {
        return h.inst.unsupported(func);
    }
    let saved = match h.inst.save(func) {
        Ok(s) => s,
        Err(s) => return s,
    };
    // SAFETY: checked non-NULL above; FMI: a pointer to the master's FMUstate variable.
    let current = unsafe { *state };
    match state_ref(current) {
        Some(old) => *old = saved,
        None => unsafe { *state = state_new(saved) },
    }
    Status::Ok
}

pub(crate) fn set_state(h: &mut Handle, func: &str, state: *mut c_void) -> Status {
    if !h.inst.can_save() {
        return h.inst.unsupported(func);
    }
    match state_ref(state) {
        Some(s) => {
            let s = s.clone();
            h.inst.restore(func, &s)
        }
        None => h.inst.error(func, "not an FMU state of this FMU"),
    }
}

pub(crate) fn free_state(h: &mut Handle, func: &str, state: *mut *mut c_void) -> Status {
    if state.is_null() {
        return Status::Ok;
    }
    // SAFETY: checked non-NULL.
    let p = unsafe { *state };
    if p.is_null() {
        return Status::Ok;
    }
    if !state_free(p) {
        return h.inst.error(func, "not an FMU state of this FMU");
    }
    // SAFETY: checked non-NULL.
    unsafe { *state = std::ptr::null_mut() };
    Status::Ok
}

pub(crate) fn state_size(
    h: &mut Handle,
    func: &str,
    state: *mut c_void,
    size: *mut usize,
) -> Status {
    match (state_ref(state), size.is_null()) {
        (Some(s), false) => {
            // SAFETY: checked non-NULL.
            unsafe { *size = s.to_bytes().len() };
            Status::Ok
        }
        _ => h
            .inst
            .error(func, "not an FMU state of this FMU, or NULL size"),
    }
}

pub(crate) fn serialize(
    h: &mut Handle,
    func: &str,
    state: *mut c_void,
    buf: *mut u8,
    size: usize,
) -> Status {
    let Some(s) = state_ref(state) else {
        return h.inst.error(func, "not an FMU state of this FMU");
    };
    let bytes = s.to_bytes();
    // SAFETY: FMI: `buf` holds `size` bytes.
    match unsafe { slice_mut(buf, size) } {
        Some(out) if out.len() >= bytes.len() => {
            out[..bytes.len()].copy_from_slice(&bytes);
            Status::Ok
        }
        _ => h.inst.error(
            func,
            &format!("buffer of {size} bytes, the state needs {}", bytes.len()),
        ),
    }
}

pub(crate) fn deserialize(
    h: &mut Handle,
    func: &str,
    buf: *const u8,
    size: usize,
    state: *mut *mut c_void,
) -> Status {
    if state.is_null() {
        return h.inst.error(func, "NULL FMUstate pointer");
    }
    // SAFETY: FMI: `buf` holds `size` bytes.
    let Some(bytes) = (unsafe { slice(buf, size) }) else {
        return h.inst.error(func, "NULL buffer");
    };
    match Saved::from_bytes(bytes) {
        Ok(s) => {
            // SAFETY: checked non-NULL; a live state given back is reused.
            let current = unsafe { *state };
            match state_ref(current) {
                Some(old) => *old = s,
                None => unsafe { *state = state_new(s) },
            }
            Status::Ok
        }
        Err(why) => h.inst.error(func, &why),
    }
}
