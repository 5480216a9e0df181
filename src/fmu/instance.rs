//! One FMU instance, FMI-version independent: the variable table, the FMI state machine
//! (a call in the wrong state gets `Error` and a logged message, and changes nothing),
//! the logger, time keeping, and FMU states (get, set, serialise). The controller and the
//! plant are [`Slave`]s; the C shims translate FMI 2.0 / 3.0 calls into these methods.

use std::collections::HashSet;

use super::vars::{Causality, Value, Var, Variability, LOG_CATEGORIES};

/// FMI status; the codes are the same in FMI 2.0 and 3.0 (`OK` = 0 … `Fatal` = 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
#[repr(i32)]
pub enum Status {
    Ok = 0,
    Warning = 1,
    Discard = 2,
    Error = 3,
    Fatal = 4,
}

/// The FMI state machine's states (co-simulation, both versions).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Instantiated,
    Initialization,
    /// FMI 2.0 stepComplete / FMI 3.0 Step Mode.
    Step,
    Terminated,
    /// A step failed (the plant diverged, the controller could not be built): only
    /// reset, free, get and terminate are allowed.
    Failed,
}

/// The logger the master gave: (status, category, message).
pub type LogFn = Box<dyn Fn(Status, &str, &str) + Send>;

/// The computation behind an FMU: the instance stores every variable's value in a table
/// indexed by value reference; a slave reads its inputs and parameters from the table and
/// writes its outputs into it.
pub trait Slave: Send {
    /// Builds the computation from the parameters (called when Initialization Mode needs
    /// outputs, and at its end) and writes the initial outputs.
    fn initialize(&mut self, values: &mut [Value], start_time: f64) -> Result<(), String>;
    /// Advances from `t` to `t + h` with the inputs in `values`; writes the outputs.
    fn do_step(&mut self, values: &mut [Value], t: f64, h: f64) -> Result<(), String>;
    /// Whether [`Slave::save`] / [`Slave::restore`] work.
    fn can_save(&self) -> bool {
        false
    }
    /// The slave's internal state as bytes.
    fn save(&self) -> Result<Vec<u8>, String> {
        Err("this FMU cannot save its state".into())
    }
    /// Restores what [`Slave::save`] returned (possibly in another process).
    fn restore(&mut self, _bytes: &[u8]) -> Result<(), String> {
        Err("this FMU cannot restore a state".into())
    }
}

/// A saved FMU state (FMI's `FMUstate`).
#[derive(Debug, Clone, PartialEq)]
pub struct Saved {
    time: f64,
    start_time: f64,
    values: Vec<Value>,
    slave: Vec<u8>,
}

const MAGIC: &[u8; 8] = b"MBMPCFS1";

impl Saved {
    /// The bytes of a serialised state.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = MAGIC.to_vec();
        b.extend(self.time.to_le_bytes());
        b.extend(self.start_time.to_le_bytes());
        b.extend((self.values.len() as u64).to_le_bytes());
        for v in &self.values {
            match v {
                Value::Real(x) => {
                    b.push(0);
                    b.extend(x.to_le_bytes());
                }
                Value::Integer(i) => {
                    b.push(1);
                    b.extend(i.to_le_bytes());
                }
                Value::Boolean(x) => {
                    b.push(2);
                    b.push(*x as u8);
                }
                Value::String(s) => {
                    b.push(3);
                    b.extend((s.len() as u64).to_le_bytes());
                    b.extend(s.as_bytes());
                }
            }
        }
        b.extend((self.slave.len() as u64).to_le_bytes());
        b.extend(&self.slave);
        b
    }

    /// Reads serialised bytes back.
    pub fn from_bytes(b: &[u8]) -> Result<Saved, String> {
        let mut r = Reader { b, at: 0 };
        if r.take(8)? != MAGIC {
            return Err("not a serialised mbmpc FMU state".into());
        }
        let time = r.f64()?;
        let start_time = r.f64()?;
        let n = r.u64()? as usize;
        if n > b.len() {
            return Err("corrupt state: too many values".into());
        }
        let mut values = Vec::with_capacity(n);
        for _ in 0..n {
            values.push(match r.take(1)?[0] {
                0 => Value::Real(r.f64()?),
                1 => Value::Integer(i32::from_le_bytes(r.array()?)),
                2 => Value::Boolean(r.take(1)?[0] != 0),
                3 => {
                    let len = r.u64()? as usize;
                    let s = r.take(len)?;
                    Value::String(String::from_utf8(s.to_vec()).map_err(|e| e.to_string())?)
                }
                t => return Err(format!("corrupt state: value tag {t}")),
            });
        }
        let len = r.u64()? as usize;
        let slave = r.take(len)?.to_vec();
        if r.at != b.len() {
            return Err("corrupt state: trailing bytes".into());
        }
        Ok(Saved {
            time,
            start_time,
            values,
            slave,
        })
    }
}

/// A little-endian byte reader for serialised states.
pub struct Reader<'a> {
    pub b: &'a [u8],
    pub at: usize,
}

impl<'a> Reader<'a> {
    pub fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.b.len());
        let end = end.ok_or_else(|| "corrupt state: truncated".to_string())?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    pub fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    pub fn f64(&mut self) -> Result<f64, String> {
        Ok(f64::from_le_bytes(self.array()?))
    }
    pub fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.array()?))
    }
}

/// One FMU instance.
pub struct Instance {
    pub name: String,
    fmi: u8,
    slave: Box<dyn Slave>,
    vars: Vec<Var>,
    values: Vec<Value>,
    phase: Phase,
    time: f64,
    start_time: f64,
    /// Parameters changed since the slave was last initialised.
    dirty: bool,
    logger: Option<LogFn>,
    logging_on: bool,
    categories: HashSet<String>,
}

fn phase_name(p: Phase, fmi: u8) -> &'static str {
    match (p, fmi) {
        (Phase::Instantiated, _) => "Instantiated",
        (Phase::Initialization, _) => "Initialization Mode",
        (Phase::Step, 2) => "stepComplete",
        (Phase::Step, _) => "Step Mode",
        (Phase::Terminated, _) => "Terminated",
        (Phase::Failed, _) => "Failed (after an error: only reset or free)",
    }
}

impl Instance {
    pub fn new(
        name: &str,
        fmi: u8,
        slave: Box<dyn Slave>,
        vars: Vec<Var>,
        logger: Option<LogFn>,
        logging_on: bool,
    ) -> Instance {
        let values = vars.iter().map(|v| v.start.clone()).collect();
        Instance {
            name: name.to_string(),
            fmi,
            slave,
            vars,
            values,
            phase: Phase::Instantiated,
            time: 0.0,
            start_time: 0.0,
            dirty: true,
            logger,
            logging_on,
            categories: LOG_CATEGORIES.iter().map(|c| c.0.to_string()).collect(),
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    pub fn time(&self) -> f64 {
        self.time
    }

    /// Logs through the master's callback: errors and warnings always (FMI: the master
    /// is told why a call failed), events only when debug logging is on for them.
    pub fn log(&self, status: Status, message: &str) {
        let category = match status {
            Status::Ok => "logEvents",
            Status::Warning | Status::Discard => "logStatusWarning",
            Status::Error | Status::Fatal => "logStatusError",
        };
        let wanted =
            status >= Status::Warning || (self.logging_on && self.categories.contains(category));
        if let (true, Some(log)) = (wanted, &self.logger) {
            log(status, category, message);
        }
    }

    /// Logs `message` as an error and returns `Error`.
    pub fn error(&self, func: &str, message: &str) -> Status {
        self.log(Status::Error, &format!("{func}: {message}"));
        Status::Error
    }

    fn require(&self, func: &str, allowed: &[Phase]) -> Result<(), Status> {
        if allowed.contains(&self.phase) {
            return Ok(());
        }
        let names: Vec<&str> = allowed.iter().map(|p| phase_name(*p, self.fmi)).collect();
        Err(self.error(
            func,
            &format!(
                "not allowed in state {} (allowed in: {})",
                phase_name(self.phase, self.fmi),
                names.join(", ")
            ),
        ))
    }

    /// fmiSetDebugLogging.
    pub fn set_debug_logging(&mut self, func: &str, on: bool, categories: &[String]) -> Status {
        for c in categories {
            if !LOG_CATEGORIES.iter().any(|k| k.0 == c) {
                return self.error(func, &format!("unknown log category `{c}`"));
            }
        }
        self.logging_on = on;
        self.categories = if categories.is_empty() {
            LOG_CATEGORIES.iter().map(|c| c.0.to_string()).collect()
        } else {
            categories.iter().cloned().collect()
        };
        Status::Ok
    }

    /// fmi2SetupExperiment (FMI 3.0 passes the start time to enterInitializationMode).
    pub fn setup_experiment(&mut self, func: &str, start_time: f64) -> Status {
        if let Err(s) = self.require(func, &[Phase::Instantiated]) {
            return s;
        }
        if !start_time.is_finite() {
            return self.error(func, "start time is not finite");
        }
        self.start_time = start_time;
        self.time = start_time;
        Status::Ok
    }

    pub fn enter_initialization(&mut self, func: &str, start_time: Option<f64>) -> Status {
        if let Err(s) = self.require(func, &[Phase::Instantiated]) {
            return s;
        }
        if let Some(t) = start_time {
            if !t.is_finite() {
                return self.error(func, "start time is not finite");
            }
            self.start_time = t;
            self.time = t;
        }
        self.phase = Phase::Initialization;
        self.dirty = true;
        Status::Ok
    }

    fn ensure_initialized(&mut self, func: &str) -> Status {
        if !self.dirty {
            return Status::Ok;
        }
        match self.slave.initialize(&mut self.values, self.start_time) {
            Ok(()) => {
                self.dirty = false;
                Status::Ok
            }
            Err(why) => {
                self.phase = Phase::Failed;
                self.error(func, &why)
            }
        }
    }

    pub fn exit_initialization(&mut self, func: &str) -> Status {
        if let Err(s) = self.require(func, &[Phase::Initialization]) {
            return s;
        }
        let s = self.ensure_initialized(func);
        if s != Status::Ok {
            return s;
        }
        self.phase = Phase::Step;
        self.log(
            Status::Ok,
            &format!("{func}: initialised at t = {}", self.start_time),
        );
        Status::Ok
    }

    pub fn terminate(&mut self, func: &str) -> Status {
        if let Err(s) = self.require(func, &[Phase::Step, Phase::Failed]) {
            return s;
        }
        self.phase = Phase::Terminated;
        Status::Ok
    }

    /// fmiReset: back to Instantiated with every variable at its start value.
    pub fn reset(&mut self, _func: &str) -> Status {
        self.values = self.vars.iter().map(|v| v.start.clone()).collect();
        self.phase = Phase::Instantiated;
        self.time = 0.0;
        self.start_time = 0.0;
        self.dirty = true;
        Status::Ok
    }

    fn var(&self, func: &str, vr: u32) -> Result<&Var, Status> {
        self.vars
            .get(vr as usize)
            .ok_or_else(|| self.error(func, &format!("no variable with value reference {vr}")))
    }

    /// Reads one variable (of the type of `want`).
    pub fn get(&mut self, func: &str, vr: u32, want: &Value) -> Result<Value, Status> {
        self.require(
            func,
            &[
                Phase::Initialization,
                Phase::Step,
                Phase::Terminated,
                Phase::Failed,
            ],
        )?;
        let var = self.var(func, vr)?;
        if !var.start.same_type(want) {
            let msg = format!("variable `{}` (vr {vr}) has another type", var.name);
            return Err(self.error(func, &msg));
        }
        if var.causality == Causality::Independent {
            return Ok(Value::Real(self.time));
        }
        if self.phase == Phase::Initialization && var.causality == Causality::Output {
            let s = self.ensure_initialized(func);
            if s != Status::Ok {
                return Err(s);
            }
        }
        Ok(self.values[vr as usize].clone())
    }

    /// Writes one variable, checking the state, its causality and its value.
    pub fn set(&mut self, func: &str, vr: u32, value: Value) -> Status {
        if let Err(s) = self.require(
            func,
            &[Phase::Instantiated, Phase::Initialization, Phase::Step],
        ) {
            return s;
        }
        let var = match self.var(func, vr) {
            Ok(v) => v,
            Err(s) => return s,
        };
        let name = var.name.clone();
        if !var.start.same_type(&value) {
            return self.error(
                func,
                &format!("variable `{name}` (vr {vr}) has another type"),
            );
        }
        let settable = match (var.causality, var.variability, self.phase) {
            (Causality::Input, _, _) => true,
            (Causality::Parameter, Variability::Fixed, p) => p != Phase::Step,
            _ => false,
        };
        if !settable {
            return self.error(
                func,
                &format!(
                    "variable `{name}` cannot be set in state {}",
                    phase_name(self.phase, self.fmi)
                ),
            );
        }
        if let Value::Real(x) = value {
            if !x.is_finite() {
                return self.error(func, &format!("value {x} for `{name}` is not finite"));
            }
        }
        if var.causality == Causality::Parameter {
            self.dirty = true;
        }
        self.values[vr as usize] = value;
        Status::Ok
    }

    /// fmiDoStep from `t` to `t + h`.
    pub fn do_step(&mut self, func: &str, t: f64, h: f64) -> Status {
        if let Err(s) = self.require(func, &[Phase::Step]) {
            return s;
        }
        if !(h.is_finite() && h > 0.0 && t.is_finite()) {
            return self.error(
                func,
                &format!("step size {h} at t = {t}: need a finite h > 0"),
            );
        }
        let tol = 1e-9 * self.time.abs().max(1.0);
        if (t - self.time).abs() > tol {
            return self.error(
                func,
                &format!(
                    "currentCommunicationPoint {t} is not the FMU's time {} (restore a state to go back)",
                    self.time
                ),
            );
        }
        match self.slave.do_step(&mut self.values, self.time, h) {
            Ok(()) => {
                self.time = t + h;
                Status::Ok
            }
            Err(why) => {
                self.phase = Phase::Failed;
                self.error(func, &why)
            }
        }
    }

    pub fn can_save(&self) -> bool {
        self.slave.can_save()
    }

    /// fmiGetFMUstate.
    pub fn save(&mut self, func: &str) -> Result<Saved, Status> {
        self.require(
            func,
            &[
                Phase::Instantiated,
                Phase::Initialization,
                Phase::Step,
                Phase::Terminated,
            ],
        )?;
        if self.phase == Phase::Initialization {
            let s = self.ensure_initialized(func);
            if s != Status::Ok {
                return Err(s);
            }
        }
        if self.dirty {
            return Err(self.error(func, "nothing to save before initialisation"));
        }
        let slave = self.slave.save().map_err(|why| self.error(func, &why))?;
        Ok(Saved {
            time: self.time,
            start_time: self.start_time,
            values: self.values.clone(),
            slave,
        })
    }

    /// fmiSetFMUstate: the instance continues from `saved` (its phase becomes Step Mode,
    /// or stays Initialization Mode).
    pub fn restore(&mut self, func: &str, saved: &Saved) -> Status {
        if let Err(s) = self.require(
            func,
            &[
                Phase::Instantiated,
                Phase::Initialization,
                Phase::Step,
                Phase::Terminated,
                Phase::Failed,
            ],
        ) {
            return s;
        }
        let fits = saved.values.len() == self.vars.len()
            && saved
                .values
                .iter()
                .zip(&self.vars)
                .all(|(v, var)| v.same_type(&var.start));
        if !fits {
            return self.error(func, "the state belongs to another FMU");
        }
        let params_differ =
            self.vars
                .iter()
                .zip(&saved.values)
                .zip(&self.values)
                .any(|((var, saved), current)| {
                    var.causality == Causality::Parameter && saved != current
                });
        if self.dirty || params_differ {
            // The slave must exist, built from the saved parameters, before its state.
            self.values = saved.values.clone();
            if let Err(why) = self.slave.initialize(&mut self.values, saved.start_time) {
                return self.error(func, &why);
            }
            self.dirty = false;
        }
        if let Err(why) = self.slave.restore(&saved.slave) {
            return self.error(func, &why);
        }
        self.values = saved.values.clone();
        self.time = saved.time;
        self.start_time = saved.start_time;
        if self.phase != Phase::Initialization {
            self.phase = Phase::Step;
        }
        Status::Ok
    }

    /// An unsupported FMI function: `Error` and a message.
    pub fn unsupported(&self, func: &str) -> Status {
        self.error(func, "not supported by this FMU")
    }
}
