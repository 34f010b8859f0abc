//! The expression language of model files: numbers, parameters and operators combined by
//! `+ - * / ^`, function calls and index sums (docs/models.md, "Expressions").
//!
//! ```text
//! expr  := term (('+' | '-') term)*
//! term  := unary (('*' | '/') unary)*
//! unary := '-' unary | '+' unary | power
//! power := atom ('^' unary)?
//! atom  := number | number 'j' | name | name '(' args ')' | '(' expr ')'
//! ```
//!
//! A value is a complex scalar or an operator on the whole space; `scalar + operator` adds the
//! scalar times the identity, `*` between operators is the matrix product.

use crate::sparse::SparseOp;
use num_complex::Complex64;

type C = Complex64;

/// A parsed expression.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Expr {
    /// A real or imaginary literal.
    Number(C),
    /// A name: a sum index, a parameter, a constant or an operator without arguments.
    Name(String),
    /// `-e`.
    Neg(Box<Expr>),
    /// `a op b` for `+ - * / ^`.
    Binary(char, Box<Expr>, Box<Expr>),
    /// `name(args)`.
    Call(String, Vec<Expr>),
}

/// Parses `src`; the error gives the byte offset.
pub(crate) fn parse(src: &str) -> Result<Expr, String> {
    let tokens = tokenize(src)?;
    if tokens.len() > MAX_TOKENS {
        return Err(format!(
            "expression of {} tokens (at most {MAX_TOKENS})",
            tokens.len()
        ));
    }
    let mut p = Parser { tokens, pos: 0 };
    let e = p.expr()?;
    match p.tokens.get(p.pos) {
        None => Ok(e),
        Some((at, t)) => Err(format!("unexpected {} at byte {at}", t.describe())),
    }
}

#[derive(Clone, Debug, PartialEq)]
enum Token {
    Number(C),
    Name(String),
    Sym(char),
}

impl Token {
    fn describe(&self) -> String {
        match self {
            Token::Number(v) => format!("number {v}"),
            Token::Name(n) => format!("name {n:?}"),
            Token::Sym(c) => format!("{c:?}"),
        }
    }
}

fn tokenize(src: &str) -> Result<Vec<(usize, Token)>, String> {
    let bytes = src.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let c = bytes[i] as char;
        if c.is_ascii_whitespace() {
            i += 1;
        } else if c.is_ascii_digit()
            || (c == '.' && bytes.get(i + 1).is_some_and(u8::is_ascii_digit))
        {
            let start = i;
            while i < bytes.len() && (bytes[i].is_ascii_digit() || bytes[i] == b'.') {
                i += 1;
            }
            if i < bytes.len() && (bytes[i] == b'e' || bytes[i] == b'E') {
                let mut k = i + 1;
                if k < bytes.len() && (bytes[k] == b'+' || bytes[k] == b'-') {
                    k += 1;
                }
                if k < bytes.len() && bytes[k].is_ascii_digit() {
                    i = k;
                    while i < bytes.len() && bytes[i].is_ascii_digit() {
                        i += 1;
                    }
                }
            }
            let text = &src[start..i];
            let v: f64 = text
                .parse()
                .ok()
                .filter(|v: &f64| v.is_finite())
                .ok_or_else(|| format!("bad number {text:?} at byte {start}"))?;
            if i < bytes.len() && bytes[i] == b'j' {
                i += 1;
                out.push((start, Token::Number(C::new(0.0, v))));
            } else {
                out.push((start, Token::Number(C::new(v, 0.0))));
            }
        } else if c.is_ascii_alphabetic() || c == '_' {
            let start = i;
            while i < bytes.len() && (bytes[i].is_ascii_alphanumeric() || bytes[i] == b'_') {
                i += 1;
            }
            out.push((start, Token::Name(src[start..i].to_string())));
        } else if "+-*/^(),".contains(c) {
            out.push((i, Token::Sym(c)));
            i += 1;
        } else {
            let ch = src[i..].chars().next().unwrap_or('?');
            return Err(format!("unexpected character {ch:?} at byte {i}"));
        }
    }
    Ok(out)
}

struct Parser {
    tokens: Vec<(usize, Token)>,
    pos: usize,
}

/// Longest expression accepted, in tokens.
const MAX_TOKENS: usize = 65_536;

/// Deepest nesting accepted (a hostile file must not overflow the stack).
const MAX_DEPTH: usize = 64;

impl Parser {
    fn peek_sym(&self) -> Option<char> {
        match self.tokens.get(self.pos) {
            Some((_, Token::Sym(c))) => Some(*c),
            _ => None,
        }
    }

    fn expect(&mut self, c: char) -> Result<(), String> {
        match self.tokens.get(self.pos) {
            Some((_, Token::Sym(s))) if *s == c => {
                self.pos += 1;
                Ok(())
            }
            Some((at, t)) => Err(format!("expected {c:?}, got {} at byte {at}", t.describe())),
            None => Err(format!("expected {c:?}, got the end")),
        }
    }

    fn expr(&mut self) -> Result<Expr, String> {
        self.expr_at(0)
    }

    fn expr_at(&mut self, depth: usize) -> Result<Expr, String> {
        if depth > MAX_DEPTH {
            return Err(format!("expression nested deeper than {MAX_DEPTH}"));
        }
        let mut e = self.term(depth)?;
        while let Some(c @ ('+' | '-')) = self.peek_sym() {
            self.pos += 1;
            let r = self.term(depth)?;
            e = Expr::Binary(c, Box::new(e), Box::new(r));
        }
        Ok(e)
    }

    fn term(&mut self, depth: usize) -> Result<Expr, String> {
        let mut e = self.unary(depth)?;
        while let Some(c @ ('*' | '/')) = self.peek_sym() {
            self.pos += 1;
            let r = self.unary(depth)?;
            e = Expr::Binary(c, Box::new(e), Box::new(r));
        }
        Ok(e)
    }

    fn unary(&mut self, depth: usize) -> Result<Expr, String> {
        if depth > MAX_DEPTH {
            return Err(format!("expression nested deeper than {MAX_DEPTH}"));
        }
        match self.peek_sym() {
            Some('-') => {
                self.pos += 1;
                Ok(Expr::Neg(Box::new(self.unary(depth + 1)?)))
            }
            Some('+') => {
                self.pos += 1;
                self.unary(depth + 1)
            }
            _ => {
                let base = self.atom(depth)?;
                if self.peek_sym() == Some('^') {
                    self.pos += 1;
                    let exp = self.unary(depth + 1)?;
                    return Ok(Expr::Binary('^', Box::new(base), Box::new(exp)));
                }
                Ok(base)
            }
        }
    }

    fn atom(&mut self, depth: usize) -> Result<Expr, String> {
        let Some((at, tok)) = self.tokens.get(self.pos).cloned() else {
            return Err("expression ends too early".into());
        };
        self.pos += 1;
        match tok {
            Token::Number(v) => Ok(Expr::Number(v)),
            Token::Name(n) => {
                if self.peek_sym() == Some('(') {
                    self.pos += 1;
                    let mut args = Vec::new();
                    if self.peek_sym() == Some(')') {
                        self.pos += 1;
                        return Ok(Expr::Call(n, args));
                    }
                    loop {
                        args.push(self.expr_at(depth + 1)?);
                        match self.peek_sym() {
                            Some(',') => self.pos += 1,
                            _ => {
                                self.expect(')')?;
                                return Ok(Expr::Call(n, args));
                            }
                        }
                    }
                }
                Ok(Expr::Name(n))
            }
            Token::Sym('(') => {
                let e = self.expr_at(depth + 1)?;
                self.expect(')')?;
                Ok(e)
            }
            Token::Sym(c) => Err(format!("unexpected {c:?} at byte {at}")),
        }
    }
}

/// The value of an expression.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Value {
    /// A complex number.
    Scalar(C),
    /// An operator on the whole space.
    Op(SparseOp),
}

/// What names mean while evaluating: sums' indices, parameters, operators.
pub(crate) trait Scope {
    /// The value of a bare name (`None`: unknown).
    fn name(&self, name: &str) -> Option<Result<Value, String>>;
    /// Whether `name` is an operator of some subsystem.
    fn is_operator(&self, name: &str) -> bool;
    /// Whether `name` is a subsystem.
    fn is_subsystem(&self, name: &str) -> bool;
    /// Operator `name` of subsystem `sub` (`None`: the one subsystem that has it), at site
    /// `index` of a chain of spins.
    fn operator(&self, name: &str, sub: Option<&str>, index: Option<i64>) -> Result<Value, String>;
    /// The whole space's dimension (for `scalar * identity`).
    fn dim(&self) -> usize;
}

/// A scope with sum indices bound on top of another.
struct Bound<'a> {
    var: &'a str,
    value: f64,
    outer: &'a dyn Scope,
}

impl Scope for Bound<'_> {
    fn name(&self, name: &str) -> Option<Result<Value, String>> {
        if name == self.var {
            Some(Ok(Value::Scalar(C::new(self.value, 0.0))))
        } else {
            self.outer.name(name)
        }
    }
    fn is_operator(&self, name: &str) -> bool {
        self.outer.is_operator(name)
    }
    fn is_subsystem(&self, name: &str) -> bool {
        self.outer.is_subsystem(name)
    }
    fn operator(&self, name: &str, sub: Option<&str>, index: Option<i64>) -> Result<Value, String> {
        self.outer.operator(name, sub, index)
    }
    fn dim(&self) -> usize {
        self.outer.dim()
    }
}

/// Longest index range of one `sum`.
const MAX_SUM_TERMS: i64 = 1 << 16;

fn as_real(v: &Value, what: &str) -> Result<f64, String> {
    match v {
        Value::Scalar(c) if c.im == 0.0 => Ok(c.re),
        Value::Scalar(c) => Err(format!("{what} must be real, got {c}")),
        Value::Op(_) => Err(format!("{what} must be a number, got an operator")),
    }
}

/// An integer index or bound.
pub(crate) fn as_integer(v: &Value, what: &str) -> Result<i64, String> {
    let x = as_real(v, what)?;
    if x.fract() != 0.0 || x.abs() > 1e9 {
        return Err(format!("{what} must be an integer, got {x}"));
    }
    Ok(x as i64)
}

fn identity_times(s: C, dim: usize) -> SparseOp {
    SparseOp::identity(dim).scaled(s)
}

fn add(a: Value, b: Value, sign: f64, dim: usize) -> Value {
    let one = C::new(sign, 0.0);
    match (a, b) {
        (Value::Scalar(x), Value::Scalar(y)) => Value::Scalar(x + one * y),
        (Value::Op(x), Value::Op(y)) => Value::Op(x.add_scaled(&y, one)),
        (Value::Op(x), Value::Scalar(y)) => Value::Op(x.add_scaled(&identity_times(y, dim), one)),
        (Value::Scalar(x), Value::Op(y)) => Value::Op(identity_times(x, dim).add_scaled(&y, one)),
    }
}

fn mul(a: Value, b: Value) -> Value {
    match (a, b) {
        (Value::Scalar(x), Value::Scalar(y)) => Value::Scalar(x * y),
        (Value::Op(x), Value::Op(y)) => Value::Op(x.mul(&y)),
        (Value::Op(x), Value::Scalar(y)) | (Value::Scalar(y), Value::Op(x)) => {
            Value::Op(x.scaled(y))
        }
    }
}

fn scalar_fn(name: &str, args: &[Value]) -> Option<Result<Value, String>> {
    if matches!(name, "max" | "min") {
        return Some(match args {
            [a, b] => (|| {
                let (a, b) = (as_real(a, name)?, as_real(b, name)?);
                Ok(Value::Scalar(C::new(
                    if name == "max" { a.max(b) } else { a.min(b) },
                    0.0,
                )))
            })(),
            _ => Err(format!("{name} takes two numbers")),
        });
    }
    if name == "abs" {
        return Some(match args {
            [Value::Scalar(z)] => Ok(Value::Scalar(C::new(z.norm(), 0.0))),
            _ => Err("abs takes one number".into()),
        });
    }
    let f: fn(C) -> C = match name {
        "sqrt" => |z| z.sqrt(),
        "exp" => |z| z.exp(),
        "cos" => |z| z.cos(),
        "sin" => |z| z.sin(),
        "cis" => |z| (C::new(0.0, 1.0) * z).exp(),
        "conj" => |z| z.conj(),
        _ => return None,
    };
    Some(match args {
        [Value::Scalar(z)] => {
            // Real arguments stay on the real functions, so sqrt(2) is f64's sqrt bit for bit.
            if z.im == 0.0 && name != "cis" {
                let x = z.re;
                let r = match name {
                    "sqrt" if x >= 0.0 => Some(x.sqrt()),
                    "exp" => Some(x.exp()),
                    "cos" => Some(x.cos()),
                    "sin" => Some(x.sin()),
                    "conj" => Some(x),
                    _ => None,
                };
                if let Some(r) = r {
                    return Some(Ok(Value::Scalar(C::new(r, 0.0))));
                }
            }
            if name == "cis" && z.im == 0.0 {
                return Some(Ok(Value::Scalar(C::from_polar(1.0, z.re))));
            }
            Ok(Value::Scalar(f(*z)))
        }
        _ => Err(format!("{name} takes one number")),
    })
}

/// Most expression nodes one evaluation visits (nested sums multiply: a file must not hang
/// its reader).
const MAX_EVALUATIONS: u64 = 1 << 22;

/// Evaluates `e` in `scope`.
pub(crate) fn eval(e: &Expr, scope: &dyn Scope) -> Result<Value, String> {
    eval_within(e, scope, &std::cell::Cell::new(MAX_EVALUATIONS))
}

fn eval_within(
    e: &Expr,
    scope: &dyn Scope,
    budget: &std::cell::Cell<u64>,
) -> Result<Value, String> {
    match budget.get().checked_sub(1) {
        Some(left) => budget.set(left),
        None => {
            return Err(format!(
                "the expression takes more than {MAX_EVALUATIONS} steps to evaluate (nested sums?)"
            ));
        }
    }
    let dim = scope.dim();
    match e {
        Expr::Number(v) => Ok(Value::Scalar(*v)),
        Expr::Name(n) => match scope.name(n) {
            Some(v) => v,
            None if scope.is_operator(n) => scope.operator(n, None, None),
            None => Err(format!("unknown name {n:?}")),
        },
        Expr::Neg(a) => Ok(mul(
            Value::Scalar(C::new(-1.0, 0.0)),
            eval_within(a, scope, budget)?,
        )),
        Expr::Binary(op, a, b) => {
            let (x, y) = (
                eval_within(a, scope, budget)?,
                eval_within(b, scope, budget)?,
            );
            match op {
                '+' => Ok(add(x, y, 1.0, dim)),
                '-' => Ok(add(x, y, -1.0, dim)),
                '*' => Ok(mul(x, y)),
                '/' => match y {
                    Value::Scalar(d) if d != C::new(0.0, 0.0) => Ok(match x {
                        Value::Scalar(n) if d.im == 0.0 && n.im == 0.0 => {
                            Value::Scalar(C::new(n.re / d.re, 0.0))
                        }
                        Value::Scalar(n) => Value::Scalar(n / d),
                        Value::Op(o) if d.im == 0.0 => Value::Op(o.scaled(C::new(1.0 / d.re, 0.0))),
                        Value::Op(o) => Value::Op(o.scaled(C::new(1.0, 0.0) / d)),
                    }),
                    Value::Scalar(_) => Err("division by zero".into()),
                    Value::Op(_) => Err("division by an operator".into()),
                },
                '^' => match x {
                    Value::Scalar(b) if b.im == 0.0 => {
                        let p = as_real(&y, "an exponent")?;
                        Ok(Value::Scalar(C::new(b.re.powf(p), 0.0)))
                    }
                    Value::Scalar(b) => {
                        let p = as_integer(&y, "the exponent of a complex number")?;
                        Ok(Value::Scalar(b.powi(p as i32)))
                    }
                    Value::Op(o) => {
                        let p = as_integer(&y, "the exponent of an operator")?;
                        if !(0..=64).contains(&p) {
                            return Err(format!("operator power {p} outside 0..=64"));
                        }
                        let mut acc = SparseOp::identity(dim);
                        for _ in 0..p {
                            acc = acc.mul(&o);
                        }
                        Ok(Value::Op(acc))
                    }
                },
                _ => unreachable!("the parser makes only + - * / ^"),
            }
        }
        Expr::Call(name, args) if name == "sum" => {
            let [Expr::Name(var), lo, hi, body] = args.as_slice() else {
                return Err("sum takes (index, first, last, expression)".into());
            };
            let lo = as_integer(&eval_within(lo, scope, budget)?, "a sum's first index")?;
            let hi = as_integer(&eval_within(hi, scope, budget)?, "a sum's last index")?;
            if hi - lo + 1 > MAX_SUM_TERMS {
                return Err(format!(
                    "sum over {} terms (at most {MAX_SUM_TERMS})",
                    hi - lo + 1
                ));
            }
            let mut acc = Value::Scalar(C::new(0.0, 0.0));
            for k in lo..=hi {
                let inner = Bound {
                    var,
                    value: k as f64,
                    outer: scope,
                };
                acc = add(acc, eval_within(body, &inner, budget)?, 1.0, dim);
            }
            Ok(acc)
        }
        Expr::Call(name, args) if name == "dag" => match args.as_slice() {
            [a] => Ok(match eval_within(a, scope, budget)? {
                Value::Scalar(z) => Value::Scalar(z.conj()),
                Value::Op(o) => Value::Op(o.adjoint()),
            }),
            _ => Err("dag takes one argument".into()),
        },
        Expr::Call(name, args) if scope.is_operator(name) => {
            let (sub, rest) = match args.first() {
                Some(Expr::Name(n)) if scope.is_subsystem(n) => (Some(n.as_str()), &args[1..]),
                Some(Expr::Name(n)) if scope.name(n).is_none() => {
                    return Err(format!("{name}({n}): no subsystem or parameter {n:?}"));
                }
                _ => (None, &args[..]),
            };
            let index = match rest {
                [] => None,
                [e] => Some(as_integer(&eval_within(e, scope, budget)?, "a site index")?),
                _ => {
                    return Err(format!("{name} takes a subsystem and a site index at most"));
                }
            };
            scope.operator(name, sub, index)
        }
        Expr::Call(name, args) => {
            let vals = args
                .iter()
                .map(|a| eval_within(a, scope, budget))
                .collect::<Result<Vec<_>, _>>()?;
            match scalar_fn(name, &vals) {
                Some(v) => v,
                None => Err(format!("unknown function or operator {name:?}")),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Numbers;
    impl Scope for Numbers {
        fn name(&self, name: &str) -> Option<Result<Value, String>> {
            (name == "g").then(|| Ok(Value::Scalar(C::new(2.0, 0.0))))
        }
        fn is_operator(&self, _: &str) -> bool {
            false
        }
        fn is_subsystem(&self, _: &str) -> bool {
            false
        }
        fn operator(&self, _: &str, _: Option<&str>, _: Option<i64>) -> Result<Value, String> {
            Err("no operators".into())
        }
        fn dim(&self) -> usize {
            1
        }
    }

    fn num(src: &str) -> C {
        match eval(&parse(src).unwrap(), &Numbers).unwrap() {
            Value::Scalar(z) => z,
            Value::Op(_) => panic!("an operator"),
        }
    }

    #[test]
    fn arithmetic_follows_the_usual_precedence() {
        assert_eq!(num("1 + 2 * 3"), C::new(7.0, 0.0));
        assert_eq!(num("-2^2"), C::new(-4.0, 0.0));
        assert_eq!(num("2^3^2"), C::new(512.0, 0.0));
        assert_eq!(num("(1 + 2j) * 1j"), C::new(-2.0, 1.0));
        assert_eq!(num("g / 4"), C::new(0.5, 0.0));
        assert_eq!(num("sqrt(2)"), C::new(2f64.sqrt(), 0.0));
        assert_eq!(num("1.5e-1 * 2"), C::new(0.3, 0.0));
        assert_eq!(num("sum(i, 0, 3, i)"), C::new(6.0, 0.0));
        assert_eq!(num("max(abs(-3), 2) + min(1, g)"), C::new(4.0, 0.0));
        assert!((num("cis(1.5707963267948966)") - C::new(0.0, 1.0)).norm() < 1e-16);
    }

    #[test]
    fn bad_expressions_say_where() {
        for (src, needle) in [
            ("1 +", "ends too early"),
            ("1 2", "unexpected number"),
            ("(1", "expected ')'"),
            ("1 $ 2", "unexpected character '$'"),
            ("h", "unknown name"),
            ("1 / 0", "division by zero"),
            ("sum(i, 0, 1e9, i)", "at most"),
            ("sum(i, 0, 60000, sum(j, 0, 60000, i * j))", "more than"),
            ("foo(1)", "unknown function"),
        ] {
            let err = parse(src).and_then(|e| eval(&e, &Numbers).map(|_| ()));
            let err = err.unwrap_err();
            assert!(err.contains(needle), "{src}: {err}");
        }
        let deep = "(".repeat(200) + "1" + &")".repeat(200);
        assert!(parse(&deep).unwrap_err().contains("deeper"));
    }
}
