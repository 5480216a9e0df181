//! The variables an FMU declares, as data, and the `modelDescription.xml` that declares
//! them for FMI 2.0 or 3.0 (one list, two spellings). Value reference 0 is `time`, the
//! independent variable; the others are numbered in declaration order.

use std::fmt::Write;

/// A variable's value. FMI 2.0 Real/Integer/Boolean/String are FMI 3.0
/// Float64/Int32/Boolean/String.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Real(f64),
    Integer(i32),
    Boolean(bool),
    String(String),
}

impl Value {
    fn type_name(&self, fmi: u8) -> &'static str {
        match (self, fmi) {
            (Value::Real(_), 2) => "Real",
            (Value::Real(_), _) => "Float64",
            (Value::Integer(_), 2) => "Integer",
            (Value::Integer(_), _) => "Int32",
            (Value::Boolean(_), _) => "Boolean",
            (Value::String(_), _) => "String",
        }
    }
    fn start_text(&self) -> String {
        match self {
            // `{:?}` prints the shortest text that reads back as the same f64.
            Value::Real(x) => format!("{x:?}"),
            Value::Integer(i) => i.to_string(),
            Value::Boolean(b) => b.to_string(),
            Value::String(s) => xml_escape(s),
        }
    }
    /// Same type as `other` (the value, not the content).
    pub fn same_type(&self, other: &Value) -> bool {
        std::mem::discriminant(self) == std::mem::discriminant(other)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Causality {
    Independent,
    Parameter,
    Input,
    Output,
    Local,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variability {
    Constant,
    Fixed,
    Discrete,
    Continuous,
}

/// One declared variable. `start` is its initial value and fixes its type.
#[derive(Debug, Clone)]
pub struct Var {
    pub name: String,
    pub vr: u32,
    pub causality: Causality,
    pub variability: Variability,
    pub start: Value,
    pub description: String,
}

/// Builds a variable list with value references in order (0 is `time`).
#[derive(Debug, Default)]
pub struct VarList {
    pub vars: Vec<Var>,
}

impl VarList {
    pub fn new() -> VarList {
        let mut l = VarList { vars: Vec::new() };
        l.add(
            "time",
            Causality::Independent,
            Variability::Continuous,
            Value::Real(0.0),
            "simulation time, s",
        );
        l
    }
    /// Adds one continuous Real variable per entry of the task's state vector, named as
    /// in dataset.csv (`q_<joint>`, `qd_<joint>`, `p_<site>_x`, ...); returns their value
    /// references in state order.
    pub fn add_state(&mut self, names: &[String], causality: Causality) -> Vec<u32> {
        names
            .iter()
            .map(|n| {
                self.add(
                    n,
                    causality,
                    Variability::Continuous,
                    Value::Real(0.0),
                    "state entry (q: rad or m, qd: rad/s or m/s, p: m, pd: m/s)",
                )
            })
            .collect()
    }

    /// Adds a variable and returns its value reference.
    pub fn add(
        &mut self,
        name: &str,
        causality: Causality,
        variability: Variability,
        start: Value,
        description: &str,
    ) -> u32 {
        let vr = self.vars.len() as u32;
        self.vars.push(Var {
            name: name.to_string(),
            vr,
            causality,
            variability,
            start,
            description: description.to_string(),
        });
        vr
    }
}

/// What goes into modelDescription.xml besides the variables.
#[derive(Debug, Clone)]
pub struct Description {
    pub fmi: u8,
    pub model_name: String,
    pub model_identifier: String,
    pub token: String,
    pub description: String,
    pub can_get_set_state: bool,
    pub step_size: f64,
    pub stop_time: f64,
}

pub(crate) fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The log categories both FMUs declare (FMI's conventional names).
pub const LOG_CATEGORIES: [(&str, &str); 3] = [
    ("logEvents", "initialisation, steps and state changes"),
    ("logStatusWarning", "warnings"),
    (
        "logStatusError",
        "errors: bad calls, bad values, failed steps",
    ),
];

fn causality_name(c: Causality) -> &'static str {
    match c {
        Causality::Independent => "independent",
        Causality::Parameter => "parameter",
        Causality::Input => "input",
        Causality::Output => "output",
        Causality::Local => "local",
    }
}

fn variability_name(v: Variability) -> &'static str {
    match v {
        Variability::Constant => "constant",
        Variability::Fixed => "fixed",
        Variability::Discrete => "discrete",
        Variability::Continuous => "continuous",
    }
}

/// Whether a variable carries a start value in the XML (independent and calculated
/// outputs do not).
fn has_start(v: &Var) -> bool {
    !matches!(v.causality, Causality::Independent | Causality::Output)
}

/// The modelDescription.xml of `vars`.
pub fn model_description(d: &Description, vars: &[Var]) -> String {
    let mut x = String::new();
    let fmi3 = d.fmi == 3;
    let _ = writeln!(x, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let token_attr = if fmi3 { "instantiationToken" } else { "guid" };
    let _ = writeln!(
        x,
        r#"<fmiModelDescription fmiVersion="{}" modelName="{}" {token_attr}="{}" description="{}" generationTool="mbmpc {}" variableNamingConvention="flat"{}>"#,
        if fmi3 { "3.0" } else { "2.0" },
        xml_escape(&d.model_name),
        xml_escape(&d.token),
        xml_escape(&d.description),
        env!("CARGO_PKG_VERSION"),
        if fmi3 {
            ""
        } else {
            r#" numberOfEventIndicators="0""#
        },
    );
    let state = if d.can_get_set_state { "true" } else { "false" };
    if fmi3 {
        let _ = writeln!(
            x,
            r#"  <CoSimulation modelIdentifier="{}" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUState="{state}" canSerializeFMUState="{state}" hasEventMode="false" providesIntermediateUpdate="false" canReturnEarlyAfterIntermediateUpdate="false"/>"#,
            d.model_identifier
        );
    } else {
        let _ = writeln!(
            x,
            r#"  <CoSimulation modelIdentifier="{}" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUstate="{state}" canSerializeFMUstate="{state}" canNotUseMemoryManagementFunctions="true"/>"#,
            d.model_identifier
        );
    }
    let _ = writeln!(x, "  <LogCategories>");
    for (name, desc) in LOG_CATEGORIES {
        let _ = writeln!(x, r#"    <Category name="{name}" description="{desc}"/>"#);
    }
    let _ = writeln!(x, "  </LogCategories>");
    let _ = writeln!(
        x,
        r#"  <DefaultExperiment startTime="0.0" stopTime="{:?}" stepSize="{:?}"/>"#,
        d.stop_time, d.step_size
    );
    let _ = writeln!(x, "  <ModelVariables>");
    for v in vars {
        // `initial` spelled out (masters such as FMPy do not apply the default).
        let initial = match v.causality {
            Causality::Parameter | Causality::Local => r#" initial="exact""#,
            Causality::Output => r#" initial="calculated""#,
            Causality::Input | Causality::Independent => "",
        };
        let common = format!(
            r#"name="{}" valueReference="{}" causality="{}" variability="{}"{initial} description="{}""#,
            xml_escape(&v.name),
            v.vr,
            causality_name(v.causality),
            variability_name(v.variability),
            xml_escape(&v.description)
        );
        let ty = v.start.type_name(d.fmi);
        if fmi3 {
            match (&v.start, has_start(v)) {
                (Value::String(s), true) => {
                    let _ = writeln!(
                        x,
                        r#"    <String {common}><Start value="{}"/></String>"#,
                        xml_escape(s)
                    );
                }
                (start, true) => {
                    let _ = writeln!(x, r#"    <{ty} {common} start="{}"/>"#, start.start_text());
                }
                (_, false) => {
                    let _ = writeln!(x, r#"    <{ty} {common}/>"#);
                }
            }
        } else if has_start(v) {
            let _ = writeln!(
                x,
                r#"    <ScalarVariable {common}><{ty} start="{}"/></ScalarVariable>"#,
                v.start.start_text()
            );
        } else {
            let _ = writeln!(
                x,
                r#"    <ScalarVariable {common}><{ty}/></ScalarVariable>"#
            );
        }
    }
    let _ = writeln!(x, "  </ModelVariables>");
    let _ = writeln!(x, "  <ModelStructure>");
    let outputs: Vec<&Var> = vars
        .iter()
        .filter(|v| v.causality == Causality::Output)
        .collect();
    if fmi3 {
        for v in &outputs {
            let _ = writeln!(x, r#"    <Output valueReference="{}"/>"#, v.vr);
        }
        for v in &outputs {
            let _ = writeln!(x, r#"    <InitialUnknown valueReference="{}"/>"#, v.vr);
        }
    } else if !outputs.is_empty() {
        // FMI 2.0 refers to variables by their 1-based index in ModelVariables.
        let index = |v: &Var| vars.iter().position(|w| w.vr == v.vr).unwrap_or(0) + 1;
        let _ = writeln!(x, "    <Outputs>");
        for v in &outputs {
            let _ = writeln!(x, r#"      <Unknown index="{}"/>"#, index(v));
        }
        let _ = writeln!(x, "    </Outputs>");
        let _ = writeln!(x, "    <InitialUnknowns>");
        for v in &outputs {
            let _ = writeln!(x, r#"      <Unknown index="{}"/>"#, index(v));
        }
        let _ = writeln!(x, "    </InitialUnknowns>");
    }
    let _ = writeln!(x, "  </ModelStructure>");
    let _ = writeln!(x, "</fmiModelDescription>");
    x
}
