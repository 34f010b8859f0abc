//! The data of supervised training: teacher datasets ([`dataset`]) and the discretisation of
//! the control into bins ([`bins`]).

pub mod bins;
pub mod dataset;
