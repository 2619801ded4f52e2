//! The Hydra override grammar, for the parts people use.
//!
//! | form            | meaning                                          |
//! |-----------------|--------------------------------------------------|
//! | `a.b=value`     | set an existing key (a missing key is an error)  |
//! | `+a.b=value`    | add a key that does not exist yet                |
//! | `++a.b=value`   | set the key, adding it if needed                 |
//! | `~a.b`          | delete a key (`~a.b=value`: only if it has that value) |
//!
//! Values: `null`, `true`/`false`, integers, floats, `[x, y]` lists (nested allowed),
//! `'single'` or `"double"` quoted strings (quotes keep commas, brackets and spaces), and
//! anything else as a plain string. An unquoted comma outside brackets is Hydra's sweep
//! syntax, which a single run cannot honour, so it is an error rather than a surprise.

use crate::error::ConfigError;
use serde_yaml::Value;

#[derive(Debug, Clone, PartialEq)]
pub enum OverrideOp {
    Set,
    Add,
    ForceAdd,
    Delete,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    pub op: OverrideOp,
    /// Dotted path, split.
    pub path: Vec<String>,
    /// `None` only for a delete without a value.
    pub value: Option<Value>,
    /// The argument as the user typed it, for error messages and `overrides.yaml`.
    pub text: String,
}

impl Override {
    pub fn dotted(&self) -> String {
        self.path.join(".")
    }
}

pub fn parse_override(text: &str) -> Result<Override, ConfigError> {
    let bad = |reason: &str| ConfigError::BadOverride { text: text.to_string(), reason: reason.to_string() };
    let (op, rest) = if let Some(rest) = text.strip_prefix("++") {
        (OverrideOp::ForceAdd, rest)
    } else if let Some(rest) = text.strip_prefix('+') {
        (OverrideOp::Add, rest)
    } else if let Some(rest) = text.strip_prefix('~') {
        (OverrideOp::Delete, rest)
    } else {
        (OverrideOp::Set, text)
    };
    let (key, value_text) = match rest.split_once('=') {
        Some((k, v)) => (k, Some(v)),
        None => (rest, None),
    };
    if value_text.is_none() && op != OverrideOp::Delete {
        return Err(bad("expected key=value"));
    }
    let path: Vec<String> = key.split('.').map(str::to_string).collect();
    if path.iter().any(|p| p.is_empty() || !p.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')) {
        return Err(bad("a key is dot-separated names of letters, digits, '_' and '-'"));
    }
    let value = match value_text {
        Some(v) => Some(parse_value(v).map_err(|reason| bad(&reason))?),
        None => None,
    };
    Ok(Override { op, path, value, text: text.to_string() })
}

/// Parses one override value.
pub fn parse_value(text: &str) -> Result<Value, String> {
    let mut parser = ValueParser { chars: text.chars().collect(), pos: 0 };
    let value = parser.value(true)?;
    parser.skip_ws();
    if parser.pos != parser.chars.len() {
        return Err(format!("unexpected '{}' at column {}", parser.chars[parser.pos], parser.pos + 1));
    }
    Ok(value)
}

struct ValueParser {
    chars: Vec<char>,
    pos: usize,
}

impl ValueParser {
    fn peek(&self) -> Option<char> {
        self.chars.get(self.pos).copied()
    }
    fn skip_ws(&mut self) {
        while self.peek().is_some_and(char::is_whitespace) {
            self.pos += 1;
        }
    }
    fn value(&mut self, top_level: bool) -> Result<Value, String> {
        self.skip_ws();
        match self.peek() {
            Some('[') => self.list(),
            Some(q @ ('\'' | '"')) => self.quoted(q),
            _ => self.plain(top_level),
        }
    }
    fn list(&mut self) -> Result<Value, String> {
        self.pos += 1; // '['
        let mut items = Vec::new();
        self.skip_ws();
        if self.peek() == Some(']') {
            self.pos += 1;
            return Ok(Value::Sequence(items));
        }
        loop {
            items.push(self.value(false)?);
            self.skip_ws();
            match self.peek() {
                Some(',') => self.pos += 1,
                Some(']') => {
                    self.pos += 1;
                    return Ok(Value::Sequence(items));
                }
                _ => return Err("unclosed list: expected ',' or ']'".to_string()),
            }
        }
    }
    fn quoted(&mut self, quote: char) -> Result<Value, String> {
        self.pos += 1;
        let mut out = String::new();
        while let Some(c) = self.peek() {
            self.pos += 1;
            if c == '\\' {
                if let Some(next) = self.peek() {
                    out.push(next);
                    self.pos += 1;
                }
            } else if c == quote {
                return Ok(Value::String(out));
            } else {
                out.push(c);
            }
        }
        Err(format!("unclosed {quote}quote"))
    }
    fn plain(&mut self, top_level: bool) -> Result<Value, String> {
        let start = self.pos;
        while let Some(c) = self.peek() {
            if c == ',' && top_level {
                return Err("a comma outside [..] is a Hydra sweep, which `run` does not do; quote the value or write a list [a,b]".to_string());
            }
            if !top_level && (c == ',' || c == ']') {
                break;
            }
            if matches!(c, '[' | ']' | '{' | '}') {
                return Err(format!("unexpected '{c}' in an unquoted value; quote it"));
            }
            self.pos += 1;
        }
        let raw: String = self.chars[start..self.pos].iter().collect();
        Ok(scalar(raw.trim()))
    }
}

fn scalar(text: &str) -> Value {
    match text {
        "null" | "~" => return Value::Null,
        "true" | "True" => return Value::Bool(true),
        "false" | "False" => return Value::Bool(false),
        _ => {}
    }
    if let Ok(i) = text.parse::<i64>() {
        return Value::Number(i.into());
    }
    let looks_numeric = text.chars().next().is_some_and(|c| c.is_ascii_digit() || c == '-' || c == '+' || c == '.');
    if looks_numeric {
        if let Ok(f) = text.parse::<f64>() {
            if f.is_finite() {
                return Value::Number(f.into());
            }
        }
    }
    Value::String(text.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn y(text: &str) -> Value {
        serde_yaml::from_str(text).expect("yaml")
    }

    #[test]
    fn grammar_table() {
        let cases: &[(&str, OverrideOp, &str, Option<&str>)] = &[
            ("a=1", OverrideOp::Set, "a", Some("1")),
            ("a.b=1.5", OverrideOp::Set, "a.b", Some("1.5")),
            ("a.b=-2", OverrideOp::Set, "a.b", Some("-2")),
            ("a.b=1e-3", OverrideOp::Set, "a.b", Some("0.001")),
            ("x=true", OverrideOp::Set, "x", Some("true")),
            ("x=False", OverrideOp::Set, "x", Some("false")),
            ("x=null", OverrideOp::Set, "x", Some("null")),
            ("x=hello", OverrideOp::Set, "x", Some("hello")),
            ("x=/scratch/a b", OverrideOp::Set, "x", Some("'/scratch/a b'")),
            ("x=", OverrideOp::Set, "x", Some("''")),
            ("x='1'", OverrideOp::Set, "x", Some("'1'")),
            ("x=\"a,b\"", OverrideOp::Set, "x", Some("'a,b'")),
            ("x=[a,b]", OverrideOp::Set, "x", Some("[a, b]")),
            ("x=[ 1 , 2.5 ,'c d']", OverrideOp::Set, "x", Some("[1, 2.5, 'c d']")),
            ("x=[[1,2],[]]", OverrideOp::Set, "x", Some("[[1, 2], []]")),
            ("x=[]", OverrideOp::Set, "x", Some("[]")),
            ("+new.key=3", OverrideOp::Add, "new.key", Some("3")),
            ("++k=v", OverrideOp::ForceAdd, "k", Some("v")),
            ("~k", OverrideOp::Delete, "k", None),
            ("~k=3", OverrideOp::Delete, "k", Some("3")),
            ("ingest.root=tests/data/x.y", OverrideOp::Set, "ingest.root", Some("tests/data/x.y")),
        ];
        for (text, op, key, value) in cases {
            let parsed = parse_override(text).unwrap_or_else(|e| panic!("{text}: {e}"));
            assert_eq!(&parsed.op, op, "{text}");
            assert_eq!(parsed.dotted(), *key, "{text}");
            assert_eq!(parsed.value, value.map(y), "{text}");
        }
    }

    #[test]
    fn errors_table() {
        for text in ["a", "+a", "a..b=1", "=1", "a b=1", "x=a,b", "x=[a,b", "x='open", "x=[a]b", "x={a: 1}"] {
            assert!(parse_override(text).is_err(), "{text} should not parse");
        }
    }
}
