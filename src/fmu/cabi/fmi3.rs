//! The FMI 3.0 functions (fmi3Functions.h), written from the standard's
//! fmi3FunctionTypes.h / fmi3PlatformTypes.h: fmi3Instance is `void*`, fmi3Boolean C
//! `bool`, fmi3ValueReference `uint32_t`, fmi3Status an `int` enum. Every function of the
//! header is exported (masters bind them all); what a Co-Simulation FMU without event
//! mode, clocks or derivatives does not do answers `Error` with a message.

use std::ffi::{c_char, c_int, c_void, CString};

use mbmpc::fmu::instance::{LogFn, Status};
use mbmpc::fmu::vars::Value;

use crate::{get_many, guard, real, set_many, slice, slice_mut, string, with, Handle};

/// fmi3LogMessageCallback.
type LogMessage = unsafe extern "C" fn(*mut c_void, c_int, *const c_char, *const c_char);

struct SendPtr(*mut c_void);
// SAFETY: only passed back to the master's callback (see fmi2.rs).
unsafe impl Send for SendPtr {}

fn logger_of(env: *mut c_void, log: Option<LogMessage>) -> Option<LogFn> {
    let log = log?;
    let env = SendPtr(env);
    Some(Box::new(
        move |status: Status, category: &str, message: &str| {
            let msg = CString::new(message.replace('\0', " ")).unwrap_or_default();
            let cat = CString::new(category).unwrap_or_default();
            let env = &env;
            // SAFETY: the master's callback with NUL-terminated strings.
            unsafe { log(env.0, status as c_int, cat.as_ptr(), msg.as_ptr()) };
        },
    ))
}

#[no_mangle]
pub extern "C" fn fmi3GetVersion() -> *const c_char {
    c"3.0".as_ptr()
}

#[no_mangle]
pub unsafe extern "C" fn fmi3SetDebugLogging(
    c: *mut c_void,
    logging_on: bool,
    n: usize,
    categories: *const *const c_char,
) -> c_int {
    with(c, "fmi3SetDebugLogging", |h| {
        let Some(cats) = slice(categories, n) else {
            return h.inst.error("fmi3SetDebugLogging", "NULL categories");
        };
        let cats: Vec<String> = cats
            .iter()
            .map(|&p| string(p).unwrap_or_default())
            .collect();
        h.inst
            .set_debug_logging("fmi3SetDebugLogging", logging_on, &cats)
    })
}

fn refuse(env: *mut c_void, log: Option<LogMessage>, func: &str, why: &str) -> *mut c_void {
    if let Some(l) = logger_of(env, log) {
        l(Status::Error, "logStatusError", &format!("{func}: {why}"));
    }
    std::ptr::null_mut()
}

#[no_mangle]
pub unsafe extern "C" fn fmi3InstantiateModelExchange(
    _name: *const c_char,
    _token: *const c_char,
    _resource_path: *const c_char,
    _visible: bool,
    _logging_on: bool,
    env: *mut c_void,
    log: Option<LogMessage>,
) -> *mut c_void {
    guard(std::ptr::null_mut(), || {
        refuse(
            env,
            log,
            "fmi3InstantiateModelExchange",
            "this FMU supports Co-Simulation only",
        )
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3InstantiateScheduledExecution(
    _name: *const c_char,
    _token: *const c_char,
    _resource_path: *const c_char,
    _visible: bool,
    _logging_on: bool,
    env: *mut c_void,
    log: Option<LogMessage>,
    _clock_update: *const c_void,
    _lock: *const c_void,
    _unlock: *const c_void,
) -> *mut c_void {
    guard(std::ptr::null_mut(), || {
        refuse(
            env,
            log,
            "fmi3InstantiateScheduledExecution",
            "this FMU supports Co-Simulation only",
        )
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3InstantiateCoSimulation(
    instance_name: *const c_char,
    token: *const c_char,
    resource_path: *const c_char,
    _visible: bool,
    logging_on: bool,
    event_mode_used: bool,
    _early_return_allowed: bool,
    _required_intermediate: *const u32,
    _n_required_intermediate: usize,
    env: *mut c_void,
    log: Option<LogMessage>,
    _intermediate_update: *const c_void,
) -> *mut c_void {
    const F: &str = "fmi3InstantiateCoSimulation";
    guard(std::ptr::null_mut(), || {
        let Some(name) = string(instance_name) else {
            return refuse(env, log, F, "instanceName is NULL");
        };
        if event_mode_used {
            return refuse(
                env,
                log,
                F,
                "this FMU has no event mode (hasEventMode=false)",
            );
        }
        let token = string(token);
        // A NULL resourcePath is allowed: the resources beside this library are used.
        let location = string(resource_path);
        match mbmpc::fmu::package::instantiate(
            &name,
            3,
            token.as_deref(),
            location.as_deref(),
            logger_of(env, log),
            logging_on,
        ) {
            Ok(inst) => crate::register(inst),
            Err((logger, why)) => {
                if let Some(l) = logger {
                    l(Status::Error, "logStatusError", &format!("{F}: {why}"));
                }
                std::ptr::null_mut()
            }
        }
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3FreeInstance(c: *mut c_void) {
    crate::free(c);
}

#[no_mangle]
pub unsafe extern "C" fn fmi3EnterInitializationMode(
    c: *mut c_void,
    _tolerance_defined: bool,
    _tolerance: f64,
    start_time: f64,
    _stop_time_defined: bool,
    _stop_time: f64,
) -> c_int {
    with(c, "fmi3EnterInitializationMode", |h| {
        h.inst
            .enter_initialization("fmi3EnterInitializationMode", Some(start_time))
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3ExitInitializationMode(c: *mut c_void) -> c_int {
    with(c, "fmi3ExitInitializationMode", |h| {
        h.inst.exit_initialization("fmi3ExitInitializationMode")
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3Terminate(c: *mut c_void) -> c_int {
    with(c, "fmi3Terminate", |h| h.inst.terminate("fmi3Terminate"))
}

#[no_mangle]
pub unsafe extern "C" fn fmi3Reset(c: *mut c_void) -> c_int {
    with(c, "fmi3Reset", |h| h.inst.reset("fmi3Reset"))
}

#[no_mangle]
pub unsafe extern "C" fn fmi3GetFloat64(
    c: *mut c_void,
    vr: *const u32,
    nvr: usize,
    v: *mut f64,
    n: usize,
) -> c_int {
    with(c, "fmi3GetFloat64", |h| {
        get_many(
            h,
            "fmi3GetFloat64",
            slice(vr, nvr),
            slice_mut(v, n),
            Value::Real(0.0),
            real,
        )
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3GetInt32(
    c: *mut c_void,
    vr: *const u32,
    nvr: usize,
    v: *mut i32,
    n: usize,
) -> c_int {
    with(c, "fmi3GetInt32", |h| {
        get_many(
            h,
            "fmi3GetInt32",
            slice(vr, nvr),
            slice_mut(v, n),
            Value::Integer(0),
            crate::integer,
        )
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3GetBoolean(
    c: *mut c_void,
    vr: *const u32,
    nvr: usize,
    v: *mut bool,
    n: usize,
) -> c_int {
    with(c, "fmi3GetBoolean", |h| {
        get_many(
            h,
            "fmi3GetBoolean",
            slice(vr, nvr),
            slice_mut(v, n),
            Value::Boolean(false),
            |v, _| matches!(v, Value::Boolean(true)),
        )
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3GetString(
    c: *mut c_void,
    vr: *const u32,
    nvr: usize,
    v: *mut *const c_char,
    n: usize,
) -> c_int {
    with(c, "fmi3GetString", |h| {
        get_many(
            h,
            "fmi3GetString",
            slice(vr, nvr),
            slice_mut(v, n),
            Value::String(String::new()),
            crate::c_string,
        )
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3SetFloat64(
    c: *mut c_void,
    vr: *const u32,
    nvr: usize,
    v: *const f64,
    n: usize,
) -> c_int {
    with(c, "fmi3SetFloat64", |h| {
        set_many(h, "fmi3SetFloat64", slice(vr, nvr), slice(v, n), |x| {
            Some(Value::Real(*x))
        })
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3SetInt32(
    c: *mut c_void,
    vr: *const u32,
    nvr: usize,
    v: *const i32,
    n: usize,
) -> c_int {
    with(c, "fmi3SetInt32", |h| {
        set_many(h, "fmi3SetInt32", slice(vr, nvr), slice(v, n), |x| {
            Some(Value::Integer(*x))
        })
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3SetBoolean(
    c: *mut c_void,
    vr: *const u32,
    nvr: usize,
    v: *const bool,
    n: usize,
) -> c_int {
    with(c, "fmi3SetBoolean", |h| {
        set_many(h, "fmi3SetBoolean", slice(vr, nvr), slice(v, n), |x| {
            Some(Value::Boolean(*x))
        })
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3SetString(
    c: *mut c_void,
    vr: *const u32,
    nvr: usize,
    v: *const *const c_char,
    n: usize,
) -> c_int {
    with(c, "fmi3SetString", |h| {
        set_many(h, "fmi3SetString", slice(vr, nvr), slice(v, n), |p| {
            crate::value_string(p)
        })
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3GetFMUState(c: *mut c_void, state: *mut *mut c_void) -> c_int {
    with(c, "fmi3GetFMUState", |h| {
        crate::get_state(h, "fmi3GetFMUState", state)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3SetFMUState(c: *mut c_void, state: *mut c_void) -> c_int {
    with(c, "fmi3SetFMUState", |h| {
        crate::set_state(h, "fmi3SetFMUState", state)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3FreeFMUState(c: *mut c_void, state: *mut *mut c_void) -> c_int {
    with(c, "fmi3FreeFMUState", |h| {
        crate::free_state(h, "fmi3FreeFMUState", state)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3SerializedFMUStateSize(
    c: *mut c_void,
    state: *mut c_void,
    size: *mut usize,
) -> c_int {
    with(c, "fmi3SerializedFMUStateSize", |h| {
        crate::state_size(h, "fmi3SerializedFMUStateSize", state, size)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3SerializeFMUState(
    c: *mut c_void,
    state: *mut c_void,
    buf: *mut u8,
    size: usize,
) -> c_int {
    with(c, "fmi3SerializeFMUState", |h| {
        crate::serialize(h, "fmi3SerializeFMUState", state, buf, size)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3DeserializeFMUState(
    c: *mut c_void,
    buf: *const u8,
    size: usize,
    state: *mut *mut c_void,
) -> c_int {
    with(c, "fmi3DeserializeFMUState", |h| {
        crate::deserialize(h, "fmi3DeserializeFMUState", buf, size, state)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi3DoStep(
    c: *mut c_void,
    t: f64,
    h_step: f64,
    _no_set_prior: bool,
    event_handling_needed: *mut bool,
    terminate_simulation: *mut bool,
    early_return: *mut bool,
    last_successful_time: *mut f64,
) -> c_int {
    with(c, "fmi3DoStep", |h| {
        if event_handling_needed.is_null()
            || terminate_simulation.is_null()
            || early_return.is_null()
            || last_successful_time.is_null()
        {
            return h.inst.error("fmi3DoStep", "NULL output argument");
        }
        let s = h.inst.do_step("fmi3DoStep", t, h_step);
        *event_handling_needed = false;
        *terminate_simulation = false;
        *early_return = false;
        *last_successful_time = h.inst.time();
        s
    })
}

fn unsupported(c: *mut c_void, func: &str) -> c_int {
    with(c, func, |h: &mut Handle| h.inst.unsupported(func))
}

/// Functions this FMU does not support: `Error` and a logged message.
macro_rules! unsupported {
    ($($name:ident($($arg:ident: $ty:ty),*);)*) => {$(
        #[no_mangle]
        pub unsafe extern "C" fn $name(c: *mut c_void $(, $arg: $ty)*) -> c_int {
            $(let _ = $arg;)*
            unsupported(c, stringify!($name))
        }
    )*};
}

type P = *const c_void;
type M = *mut c_void;

unsupported! {
    fmi3EnterEventMode();
    fmi3GetFloat32(vr: P, nvr: usize, v: M, n: usize);
    fmi3GetInt8(vr: P, nvr: usize, v: M, n: usize);
    fmi3GetUInt8(vr: P, nvr: usize, v: M, n: usize);
    fmi3GetInt16(vr: P, nvr: usize, v: M, n: usize);
    fmi3GetUInt16(vr: P, nvr: usize, v: M, n: usize);
    fmi3GetUInt32(vr: P, nvr: usize, v: M, n: usize);
    fmi3GetInt64(vr: P, nvr: usize, v: M, n: usize);
    fmi3GetUInt64(vr: P, nvr: usize, v: M, n: usize);
    fmi3GetBinary(vr: P, nvr: usize, sizes: M, v: M, n: usize);
    fmi3GetClock(vr: P, nvr: usize, v: M);
    fmi3SetFloat32(vr: P, nvr: usize, v: P, n: usize);
    fmi3SetInt8(vr: P, nvr: usize, v: P, n: usize);
    fmi3SetUInt8(vr: P, nvr: usize, v: P, n: usize);
    fmi3SetInt16(vr: P, nvr: usize, v: P, n: usize);
    fmi3SetUInt16(vr: P, nvr: usize, v: P, n: usize);
    fmi3SetUInt32(vr: P, nvr: usize, v: P, n: usize);
    fmi3SetInt64(vr: P, nvr: usize, v: P, n: usize);
    fmi3SetUInt64(vr: P, nvr: usize, v: P, n: usize);
    fmi3SetBinary(vr: P, nvr: usize, sizes: P, v: P, n: usize);
    fmi3SetClock(vr: P, nvr: usize, v: P);
    fmi3GetNumberOfVariableDependencies(vr: u32, n: M);
    fmi3GetVariableDependencies(dependent: u32, a: M, b: M, d: M, e: M, n: usize);
    fmi3GetDirectionalDerivative(u: P, nu: usize, k: P, nk: usize, s: P, ns: usize, o: M, no: usize);
    fmi3GetAdjointDerivative(u: P, nu: usize, k: P, nk: usize, s: P, ns: usize, o: M, no: usize);
    fmi3EnterConfigurationMode();
    fmi3ExitConfigurationMode();
    fmi3GetIntervalDecimal(vr: P, nvr: usize, i: M, q: M);
    fmi3GetIntervalFraction(vr: P, nvr: usize, c: M, r: M, q: M);
    fmi3GetShiftDecimal(vr: P, nvr: usize, s: M);
    fmi3GetShiftFraction(vr: P, nvr: usize, c: M, r: M);
    fmi3SetIntervalDecimal(vr: P, nvr: usize, i: P);
    fmi3SetIntervalFraction(vr: P, nvr: usize, c: P, r: P);
    fmi3SetShiftDecimal(vr: P, nvr: usize, s: P);
    fmi3SetShiftFraction(vr: P, nvr: usize, c: P, r: P);
    fmi3EvaluateDiscreteStates();
    fmi3UpdateDiscreteStates(a: M, b: M, d: M, e: M, f: M, g: M);
    fmi3EnterContinuousTimeMode();
    fmi3CompletedIntegratorStep(no_set: bool, a: M, b: M);
    fmi3SetTime(t: f64);
    fmi3SetContinuousStates(x: P, n: usize);
    fmi3GetContinuousStateDerivatives(x: M, n: usize);
    fmi3GetEventIndicators(x: M, n: usize);
    fmi3GetContinuousStates(x: M, n: usize);
    fmi3GetNominalsOfContinuousStates(x: M, n: usize);
    fmi3GetNumberOfEventIndicators(n: M);
    fmi3GetNumberOfContinuousStates(n: M);
    fmi3EnterStepMode();
    fmi3GetOutputDerivatives(vr: P, nvr: usize, o: P, v: M, n: usize);
    fmi3ActivateModelPartition(clock: u32, t: f64);
}
