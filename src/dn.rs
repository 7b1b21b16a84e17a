//! Distinguished names as data (issue 34): a client certificate's subject and the subjects
//! the settings' `tls_clients` name are compared as parsed names — a sequence of relative
//! distinguished names, each a set of (attribute type, value) pairs — never as display
//! strings. So a certificate whose one CN is `cell-3,O=Plant` is not the subject
//! `CN=cell-3,O=Plant`.
//!
//! The text form is RFC 4514's: `type=value` pairs joined by `,` (one RDN after the next)
//! or `+` (attributes of one RDN), with `\,` `\+` `\"` `\\` `\;` `\<` `\>` `\=` `\ ` `\#`
//! and `\XX` (a byte in hex) escapes. Two departures, both documented in the README:
//! - the RDNs are written in the certificate's order (`CN=cell-3,O=Plant` for a subject
//!   whose first RDN is the CN), as flexstate always wrote them; RFC 4514 writes the last
//!   first;
//! - unescaped spaces around a separator are ignored (`CN=cell-3, O=Plant`), as RFC 2253
//!   parsers commonly allow.
//!
//! Types are matched case-insensitively by name or dotted OID (`CN` is `cn` is `2.5.4.3`);
//! values exactly (no case folding). What it does not do: `#hex` (BER) values, or matching
//! rules beyond equality.

use std::fmt;

/// The attribute types known by name, with their OIDs (RFC 4514 §3 and the common X.520
/// and PKCS #9 ones).
const KNOWN: &[(&str, &str)] = &[
    ("CN", "2.5.4.3"),
    ("SN", "2.5.4.4"),
    ("SERIALNUMBER", "2.5.4.5"),
    ("C", "2.5.4.6"),
    ("L", "2.5.4.7"),
    ("ST", "2.5.4.8"),
    ("STREET", "2.5.4.9"),
    ("O", "2.5.4.10"),
    ("OU", "2.5.4.11"),
    ("TITLE", "2.5.4.12"),
    ("GN", "2.5.4.42"),
    ("DC", "0.9.2342.19200300.100.1.25"),
    ("UID", "0.9.2342.19200300.100.1.1"),
    ("EMAILADDRESS", "1.2.840.113549.1.9.1"),
];

/// Why a subject written as text is not a distinguished name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DnError {
    /// Nothing, or only separators.
    #[error("a subject has at least one attribute, like CN=cell-3")]
    Empty,
    /// A pair without `=`.
    #[error("'{0}' is not type=value")]
    NoEquals(String),
    /// A type that is neither a known name nor a dotted OID.
    #[error(
        "'{0}' is not an attribute type: use CN, O, OU, C, L, ST, DC, UID, ... or a dotted OID"
    )]
    UnknownType(String),
    /// An empty value.
    #[error("attribute {0} has no value")]
    EmptyValue(String),
    /// A character RFC 4514 requires escaped, unescaped.
    #[error("'{0}' must be escaped in a value (\\{0})")]
    Unescaped(char),
    /// A `\` not followed by a special character or two hex digits.
    #[error(
        "a '\\' escapes one of , + \" \\ ; < > = # or a space, or is followed by two hex digits"
    )]
    BadEscape,
    /// A `#hex` value.
    #[error("#hex (BER-encoded) values are not supported: write the value as text")]
    HexValue,
    /// Escaped bytes that are not UTF-8.
    #[error("the escaped bytes of a value are not UTF-8")]
    NotUtf8,
}

/// One attribute: its type as a dotted OID, its value.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
struct Attribute {
    oid: String,
    value: String,
}

/// A distinguished name: its RDNs in the certificate's order, each RDN's attributes sorted
/// (an RDN is a set).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct DistinguishedName {
    rdns: Vec<Vec<Attribute>>,
}

/// The dotted OID of a type written as a name or an OID.
fn oid_of(kind: &str) -> Result<String, DnError> {
    if let Some((_, oid)) = KNOWN.iter().find(|(n, _)| n.eq_ignore_ascii_case(kind)) {
        return Ok((*oid).to_owned());
    }
    let dotted = kind.split('.').count() >= 2
        && kind
            .split('.')
            .all(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_digit()));
    if dotted {
        Ok(kind.to_owned())
    } else {
        Err(DnError::UnknownType(kind.to_owned()))
    }
}

fn hex_digit(c: char) -> Option<u8> {
    c.to_digit(16).and_then(|d| u8::try_from(d).ok())
}

/// Reads one value from `chars` up to an unescaped `,` or `+` (returned), or the end.
fn read_value(
    chars: &mut std::iter::Peekable<std::str::Chars<'_>>,
) -> Result<(String, Option<char>), DnError> {
    let mut bytes = Vec::new();
    // Bytes up to here were escaped (their trailing spaces are kept).
    let mut kept = 0;
    let mut started = false;
    let mut end = None;
    while let Some(c) = chars.next() {
        match c {
            ',' | '+' => {
                end = Some(c);
                break;
            }
            '\\' => {
                let e = chars.next().ok_or(DnError::BadEscape)?;
                if let Some(hi) = hex_digit(e) {
                    let lo = chars.next().and_then(hex_digit).ok_or(DnError::BadEscape)?;
                    bytes.push(hi << 4 | lo);
                } else if ",+\"\\;<>=# ".contains(e) {
                    let mut buf = [0u8; 4];
                    bytes.extend_from_slice(e.encode_utf8(&mut buf).as_bytes());
                } else {
                    return Err(DnError::BadEscape);
                }
                kept = bytes.len();
                started = true;
            }
            '"' | ';' | '<' | '>' => return Err(DnError::Unescaped(c)),
            ' ' if !started => {}
            '#' if !started => return Err(DnError::HexValue),
            _ => {
                let mut buf = [0u8; 4];
                bytes.extend_from_slice(c.encode_utf8(&mut buf).as_bytes());
                started = true;
            }
        }
    }
    // Unescaped trailing spaces are not part of the value.
    while bytes.len() > kept && bytes.last() == Some(&b' ') {
        bytes.pop();
    }
    let value = String::from_utf8(bytes).map_err(|_| DnError::NotUtf8)?;
    Ok((value, end))
}

impl std::str::FromStr for DistinguishedName {
    type Err = DnError;

    /// Parses RFC 4514 text (RDNs in the certificate's order, spaces around separators
    /// ignored).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let mut rdns = Vec::new();
        let mut rdn = Vec::new();
        let mut chars = s.chars().peekable();
        while chars.peek().is_some() {
            let mut kind = String::new();
            let mut equals = false;
            for c in chars.by_ref() {
                match c {
                    '=' => {
                        equals = true;
                        break;
                    }
                    ',' | '+' => break,
                    _ => kind.push(c),
                }
            }
            let kind = kind.trim();
            if !equals {
                return Err(DnError::NoEquals(kind.to_owned()));
            }
            let oid = oid_of(kind)?;
            let (value, end) = read_value(&mut chars)?;
            if value.is_empty() {
                return Err(DnError::EmptyValue(kind.to_owned()));
            }
            rdn.push(Attribute { oid, value });
            if end != Some('+') {
                rdn.sort();
                rdns.push(std::mem::take(&mut rdn));
            }
        }
        if !rdn.is_empty() {
            rdn.sort();
            rdns.push(rdn);
        }
        if rdns.is_empty() {
            return Err(DnError::Empty);
        }
        Ok(Self { rdns })
    }
}

impl DistinguishedName {
    /// The subject of a parsed certificate, `None` when an attribute's value is not a
    /// string (such a certificate names no client identity).
    pub fn of_x509(name: &x509_parser::x509::X509Name<'_>) -> Option<Self> {
        let mut rdns = Vec::new();
        for rdn in name.iter() {
            let mut attrs: Vec<Attribute> = rdn
                .iter()
                .map(|a| {
                    Some(Attribute {
                        oid: a.attr_type().to_id_string(),
                        value: a.as_str().ok()?.to_owned(),
                    })
                })
                .collect::<Option<_>>()?;
            attrs.sort();
            rdns.push(attrs);
        }
        (!rdns.is_empty()).then_some(Self { rdns })
    }
}

/// Writes `value` with RFC 4514's escapes.
fn write_escaped(f: &mut fmt::Formatter<'_>, value: &str) -> fmt::Result {
    let last = value.chars().count().saturating_sub(1);
    for (i, c) in value.chars().enumerate() {
        let special = matches!(c, ',' | '+' | '"' | '\\' | ';' | '<' | '>' | '=')
            || (i == 0 && matches!(c, '#' | ' '))
            || (i == last && c == ' ');
        if special {
            write!(f, "\\{c}")?;
        } else if c.is_control() {
            let mut buf = [0u8; 4];
            for b in c.encode_utf8(&mut buf).bytes() {
                write!(f, "\\{b:02X}")?;
            }
        } else {
            write!(f, "{c}")?;
        }
    }
    Ok(())
}

impl fmt::Display for DistinguishedName {
    /// RFC 4514 text in the certificate's order, known types by name: what
    /// [`str::parse`] reads back to the same name.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, rdn) in self.rdns.iter().enumerate() {
            if i > 0 {
                f.write_str(",")?;
            }
            for (j, a) in rdn.iter().enumerate() {
                if j > 0 {
                    f.write_str("+")?;
                }
                let name = KNOWN.iter().find(|(_, o)| *o == a.oid).map(|(n, _)| *n);
                write!(f, "{}=", name.unwrap_or(&a.oid))?;
                write_escaped(f, &a.value)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dn(s: &str) -> DistinguishedName {
        s.parse().unwrap_or_else(|e| panic!("{s}: {e}"))
    }

    #[test]
    fn an_escaped_comma_is_part_of_one_value_not_a_second_attribute() {
        let one_cn = dn(r"CN=cell-3\,O=Plant");
        let two = dn("CN=cell-3,O=Plant");
        assert_ne!(one_cn, two);
        assert_eq!(one_cn.rdns.len(), 1);
        assert_eq!(one_cn.rdns[0][0].value, "cell-3,O=Plant");
        assert_eq!(two.rdns.len(), 2);
        // Written back with its escape, and read back to the same name.
        assert_eq!(one_cn.to_string(), r"CN=cell-3\,O\=Plant");
        assert_eq!(dn(&one_cn.to_string()), one_cn);
    }

    #[test]
    fn types_match_by_name_or_oid_in_any_case_and_spaces_around_separators_are_ignored() {
        assert_eq!(dn("CN=cell-3, O=Plant"), dn("cn=cell-3,2.5.4.10=Plant"));
        assert_eq!(dn(" CN = cell-3 "), dn("CN=cell-3"));
        // An escaped trailing space is kept.
        assert_ne!(dn(r"CN=cell-3\ "), dn("CN=cell-3"));
        // Values are compared exactly.
        assert_ne!(dn("CN=Cell-3"), dn("CN=cell-3"));
        // An RDN is a set; the RDNs are a sequence.
        assert_eq!(dn("CN=a+OU=b,O=c"), dn("OU=b+CN=a,O=c"));
        assert_ne!(dn("CN=a,O=c"), dn("O=c,CN=a"));
    }

    #[test]
    fn hex_escapes_and_every_special_character_round_trip() {
        assert_eq!(dn(r"CN=caf\C3\A9").rdns[0][0].value, "café");
        let tricky = dn(r#"CN=\#a\,b\+c\"d\\e\;f\<g\>h\=i\ "#);
        assert_eq!(tricky.rdns[0][0].value, "#a,b+c\"d\\e;f<g>h=i ");
        assert_eq!(dn(&tricky.to_string()), tricky);
    }

    #[test]
    fn malformed_subjects_are_refused_naming_what_is_wrong() {
        for (text, want) in [
            ("", DnError::Empty),
            ("cell-3", DnError::NoEquals("cell-3".into())),
            ("XX=cell-3", DnError::UnknownType("XX".into())),
            ("CN=", DnError::EmptyValue("CN".into())),
            ("CN=a;O=b", DnError::Unescaped(';')),
            ("CN=a\"b", DnError::Unescaped('"')),
            (r"CN=a\q", DnError::BadEscape),
            (r"CN=a\4", DnError::BadEscape),
            ("CN=#0403", DnError::HexValue),
            (r"CN=\FF", DnError::NotUtf8),
        ] {
            assert_eq!(text.parse::<DistinguishedName>(), Err(want), "{text:?}");
        }
    }
}
