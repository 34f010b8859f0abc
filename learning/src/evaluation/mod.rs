//! Evaluation of policies on held-out noise, as `qloop eval` runs it: the qubit and cavity
//! scenarios ([`scenarios`], evaluated by [`qubit`]) and the Ising chain's Table II
//! ([`ising`]), with the plots of their mean curves ([`plot`]); and how fine the optimal
//! policy's dynamic program must be ([`optimal`]). The command line parses,
//! prints and writes the report; everything measured is computed here.

pub mod ising;
pub mod optimal;
pub mod plot;
pub mod qubit;
pub mod scenarios;
