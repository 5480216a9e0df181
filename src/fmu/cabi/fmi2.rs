//! The FMI 2.0 Co-Simulation functions (fmi2Functions.h), written from the standard's
//! fmi2FunctionTypes.h / fmi2TypesPlatform.h: fmi2Component is `void*`, fmi2Real
//! `double`, fmi2Integer and fmi2Boolean `int`, fmi2ValueReference `unsigned int`, the
//! enums `int`. Model Exchange functions are not exported (a Co-Simulation-only FMU).

use std::ffi::{c_char, c_int, c_void, CString};

use mbmpc::fmu::instance::{LogFn, Status};
use mbmpc::fmu::vars::Value;

use crate::{get_many, guard, real, set_many, slice, slice_mut, string, with, Handle};

/// fmi2CallbackLogger: printf-style, variadic.
type Logger =
    unsafe extern "C" fn(*mut c_void, *const c_char, c_int, *const c_char, *const c_char, ...);

/// fmi2CallbackFunctions.
#[repr(C)]
pub struct CallbackFunctions {
    logger: Option<Logger>,
    allocate_memory: Option<unsafe extern "C" fn(usize, usize) -> *mut c_void>,
    free_memory: Option<unsafe extern "C" fn(*mut c_void)>,
    step_finished: Option<unsafe extern "C" fn(*mut c_void, c_int)>,
    component_environment: *mut c_void,
}

struct SendPtr(*mut c_void);
// SAFETY: the environment pointer is only passed back to the master's logger, on the
// thread that calls into the instance (FMI forbids concurrent calls on one instance).
unsafe impl Send for SendPtr {}

const FMI2_TRUE: c_int = 1;

fn logger_of(name: &str, f: &CallbackFunctions) -> Option<LogFn> {
    let log = f.logger?;
    let env = SendPtr(f.component_environment);
    let name = CString::new(name.replace('\0', " ")).unwrap_or_default();
    Some(Box::new(
        move |status: Status, category: &str, message: &str| {
            // The message is a printf format: escape '%'.
            let msg =
                CString::new(message.replace('%', "%%").replace('\0', " ")).unwrap_or_default();
            let cat = CString::new(category).unwrap_or_default();
            let env = &env;
            // SAFETY: the master's logger, called with NUL-terminated strings and no varargs.
            unsafe {
                log(
                    env.0,
                    name.as_ptr(),
                    status as c_int,
                    cat.as_ptr(),
                    msg.as_ptr(),
                )
            };
        },
    ))
}

#[no_mangle]
pub extern "C" fn fmi2GetTypesPlatform() -> *const c_char {
    c"default".as_ptr()
}

#[no_mangle]
pub extern "C" fn fmi2GetVersion() -> *const c_char {
    c"2.0".as_ptr()
}

#[no_mangle]
pub unsafe extern "C" fn fmi2Instantiate(
    instance_name: *const c_char,
    fmu_type: c_int,
    guid: *const c_char,
    resource_location: *const c_char,
    functions: *const CallbackFunctions,
    _visible: c_int,
    logging_on: c_int,
) -> *mut c_void {
    guard(std::ptr::null_mut(), || {
        let Some(f) = functions.as_ref() else {
            return std::ptr::null_mut();
        };
        let name = string(instance_name).unwrap_or_else(|| "mbmpc".into());
        let logger = logger_of(&name, f);
        let fail = |logger: Option<LogFn>, why: &str| {
            if let Some(l) = logger {
                l(
                    Status::Error,
                    "logStatusError",
                    &format!("fmi2Instantiate: {why}"),
                );
            }
            std::ptr::null_mut()
        };
        if instance_name.is_null() {
            return fail(logger, "instanceName is NULL");
        }
        if fmu_type != 1 {
            return fail(logger, "this FMU supports Co-Simulation only");
        }
        let guid = string(guid);
        let location = string(resource_location);
        match mbmpc::fmu::package::instantiate(
            &name,
            2,
            guid.as_deref(),
            location.as_deref(),
            logger,
            logging_on == FMI2_TRUE,
        ) {
            Ok(inst) => crate::register(inst),
            Err((logger, why)) => fail(logger, &why),
        }
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2FreeInstance(c: *mut c_void) {
    crate::free(c);
}

#[no_mangle]
pub unsafe extern "C" fn fmi2SetDebugLogging(
    c: *mut c_void,
    logging_on: c_int,
    n: usize,
    categories: *const *const c_char,
) -> c_int {
    with(c, "fmi2SetDebugLogging", |h| {
        let Some(cats) = slice(categories, n) else {
            return h.inst.error("fmi2SetDebugLogging", "NULL categories");
        };
        let cats: Vec<String> = cats
            .iter()
            .map(|&p| string(p).unwrap_or_default())
            .collect();
        h.inst
            .set_debug_logging("fmi2SetDebugLogging", logging_on == FMI2_TRUE, &cats)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2SetupExperiment(
    c: *mut c_void,
    _tolerance_defined: c_int,
    _tolerance: f64,
    start_time: f64,
    _stop_time_defined: c_int,
    _stop_time: f64,
) -> c_int {
    with(c, "fmi2SetupExperiment", |h| {
        h.inst.setup_experiment("fmi2SetupExperiment", start_time)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2EnterInitializationMode(c: *mut c_void) -> c_int {
    with(c, "fmi2EnterInitializationMode", |h| {
        h.inst
            .enter_initialization("fmi2EnterInitializationMode", None)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2ExitInitializationMode(c: *mut c_void) -> c_int {
    with(c, "fmi2ExitInitializationMode", |h| {
        h.inst.exit_initialization("fmi2ExitInitializationMode")
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2Terminate(c: *mut c_void) -> c_int {
    with(c, "fmi2Terminate", |h| h.inst.terminate("fmi2Terminate"))
}

#[no_mangle]
pub unsafe extern "C" fn fmi2Reset(c: *mut c_void) -> c_int {
    with(c, "fmi2Reset", |h| h.inst.reset("fmi2Reset"))
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetReal(
    c: *mut c_void,
    vr: *const u32,
    n: usize,
    v: *mut f64,
) -> c_int {
    with(c, "fmi2GetReal", |h| {
        get_many(
            h,
            "fmi2GetReal",
            slice(vr, n),
            slice_mut(v, n),
            Value::Real(0.0),
            real,
        )
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetInteger(
    c: *mut c_void,
    vr: *const u32,
    n: usize,
    v: *mut c_int,
) -> c_int {
    with(c, "fmi2GetInteger", |h| {
        get_many(
            h,
            "fmi2GetInteger",
            slice(vr, n),
            slice_mut(v, n),
            Value::Integer(0),
            crate::integer,
        )
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetBoolean(
    c: *mut c_void,
    vr: *const u32,
    n: usize,
    v: *mut c_int,
) -> c_int {
    with(c, "fmi2GetBoolean", |h| {
        get_many(
            h,
            "fmi2GetBoolean",
            slice(vr, n),
            slice_mut(v, n),
            Value::Boolean(false),
            |v, _| matches!(v, Value::Boolean(true)) as c_int,
        )
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetString(
    c: *mut c_void,
    vr: *const u32,
    n: usize,
    v: *mut *const c_char,
) -> c_int {
    with(c, "fmi2GetString", |h| {
        get_many(
            h,
            "fmi2GetString",
            slice(vr, n),
            slice_mut(v, n),
            Value::String(String::new()),
            crate::c_string,
        )
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2SetReal(
    c: *mut c_void,
    vr: *const u32,
    n: usize,
    v: *const f64,
) -> c_int {
    with(c, "fmi2SetReal", |h| {
        set_many(h, "fmi2SetReal", slice(vr, n), slice(v, n), |x| {
            Some(Value::Real(*x))
        })
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2SetInteger(
    c: *mut c_void,
    vr: *const u32,
    n: usize,
    v: *const c_int,
) -> c_int {
    with(c, "fmi2SetInteger", |h| {
        set_many(h, "fmi2SetInteger", slice(vr, n), slice(v, n), |x| {
            Some(Value::Integer(*x))
        })
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2SetBoolean(
    c: *mut c_void,
    vr: *const u32,
    n: usize,
    v: *const c_int,
) -> c_int {
    with(c, "fmi2SetBoolean", |h| {
        set_many(h, "fmi2SetBoolean", slice(vr, n), slice(v, n), |x| {
            Some(Value::Boolean(*x != 0))
        })
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2SetString(
    c: *mut c_void,
    vr: *const u32,
    n: usize,
    v: *const *const c_char,
) -> c_int {
    with(c, "fmi2SetString", |h| {
        set_many(h, "fmi2SetString", slice(vr, n), slice(v, n), |p| {
            crate::value_string(p)
        })
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetFMUstate(c: *mut c_void, state: *mut *mut c_void) -> c_int {
    with(c, "fmi2GetFMUstate", |h| {
        crate::get_state(h, "fmi2GetFMUstate", state)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2SetFMUstate(c: *mut c_void, state: *mut c_void) -> c_int {
    with(c, "fmi2SetFMUstate", |h| {
        crate::set_state(h, "fmi2SetFMUstate", state)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2FreeFMUstate(c: *mut c_void, state: *mut *mut c_void) -> c_int {
    with(c, "fmi2FreeFMUstate", |h| {
        crate::free_state(h, "fmi2FreeFMUstate", state)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2SerializedFMUstateSize(
    c: *mut c_void,
    state: *mut c_void,
    size: *mut usize,
) -> c_int {
    with(c, "fmi2SerializedFMUstateSize", |h| {
        crate::state_size(h, "fmi2SerializedFMUstateSize", state, size)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2SerializeFMUstate(
    c: *mut c_void,
    state: *mut c_void,
    buf: *mut u8,
    size: usize,
) -> c_int {
    with(c, "fmi2SerializeFMUstate", |h| {
        crate::serialize(h, "fmi2SerializeFMUstate", state, buf, size)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2DeSerializeFMUstate(
    c: *mut c_void,
    buf: *const u8,
    size: usize,
    state: *mut *mut c_void,
) -> c_int {
    with(c, "fmi2DeSerializeFMUstate", |h| {
        crate::deserialize(h, "fmi2DeSerializeFMUstate", buf, size, state)
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetDirectionalDerivative(
    c: *mut c_void,
    _unknown: *const u32,
    _n_unknown: usize,
    _known: *const u32,
    _n_known: usize,
    _dv_known: *const f64,
    _dv_unknown: *mut f64,
) -> c_int {
    unsupported(c, "fmi2GetDirectionalDerivative")
}

#[no_mangle]
pub unsafe extern "C" fn fmi2SetRealInputDerivatives(
    c: *mut c_void,
    _vr: *const u32,
    _n: usize,
    _order: *const c_int,
    _value: *const f64,
) -> c_int {
    unsupported(c, "fmi2SetRealInputDerivatives")
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetRealOutputDerivatives(
    c: *mut c_void,
    _vr: *const u32,
    _n: usize,
    _order: *const c_int,
    _value: *mut f64,
) -> c_int {
    unsupported(c, "fmi2GetRealOutputDerivatives")
}

#[no_mangle]
pub unsafe extern "C" fn fmi2DoStep(
    c: *mut c_void,
    t: f64,
    h_step: f64,
    _no_set_prior: c_int,
) -> c_int {
    with(c, "fmi2DoStep", |h| h.inst.do_step("fmi2DoStep", t, h_step))
}

#[no_mangle]
pub unsafe extern "C" fn fmi2CancelStep(c: *mut c_void) -> c_int {
    unsupported(c, "fmi2CancelStep")
}

fn unsupported(c: *mut c_void, func: &str) -> c_int {
    with(c, func, |h: &mut Handle| h.inst.unsupported(func))
}

/// fmi2StatusKind values.
const LAST_SUCCESSFUL_TIME: c_int = 2;
const TERMINATED: c_int = 3;

#[no_mangle]
pub unsafe extern "C" fn fmi2GetStatus(c: *mut c_void, _kind: c_int, _value: *mut c_int) -> c_int {
    // doStep is synchronous: there is never a pending status.
    with(c, "fmi2GetStatus", |_| Status::Discard)
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetRealStatus(c: *mut c_void, kind: c_int, value: *mut f64) -> c_int {
    with(c, "fmi2GetRealStatus", |h| {
        if kind != LAST_SUCCESSFUL_TIME || value.is_null() {
            return Status::Discard;
        }
        *value = h.inst.time();
        Status::Ok
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetIntegerStatus(
    c: *mut c_void,
    _kind: c_int,
    _value: *mut c_int,
) -> c_int {
    with(c, "fmi2GetIntegerStatus", |_| Status::Discard)
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetBooleanStatus(
    c: *mut c_void,
    kind: c_int,
    value: *mut c_int,
) -> c_int {
    with(c, "fmi2GetBooleanStatus", |_| {
        if kind != TERMINATED || value.is_null() {
            return Status::Discard;
        }
        *value = 0;
        Status::Ok
    })
}

#[no_mangle]
pub unsafe extern "C" fn fmi2GetStringStatus(
    c: *mut c_void,
    _kind: c_int,
    _value: *mut *const c_char,
) -> c_int {
    with(c, "fmi2GetStringStatus", |_| Status::Discard)
}
