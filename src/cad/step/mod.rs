//! STEP (ISO 10303-21) files of AP203, AP214 and AP242: the tokenizer
//! ([`lexer`]), the exchange structure ([`records`]) and the faces'
//! geometry and topology resolved from the entity graph ([`geometry`]).
//!
//! Written here rather than taken from a crate: the Rust STEP readers
//! (ruststep with its generated schema bindings, truck-stepio on top of it,
//! whose input side its own documentation calls unfinished) bring a large
//! tree for the few entities a face reference needs, and freeformd needs
//! what they do not promise: every error a sentence with its line, and
//! every input bounded (size, instance count, nesting depth) so that a
//! hostile file is refused, never a stack overflow or a panic.

pub mod geometry;
pub mod lexer;
pub mod records;

use super::{CadError, CadModel};

/// The faces of a STEP file's text.
pub(crate) fn parse_step(text: &[u8]) -> Result<CadModel, CadError> {
    let tokens = lexer::tokenize(text).map_err(|e| CadError::at(e.line, e.message))?;
    let table = records::parse(&tokens).map_err(|e| CadError::at(e.line, e.message))?;
    drop(tokens);
    geometry::model(&table)
}
