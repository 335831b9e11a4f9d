//! One module per subcommand; no command imports another.

pub mod backbone;
pub mod eval;
pub mod flops;
pub mod init_model;
pub mod merge;
pub mod run;
pub mod serve;
pub mod sweep;
pub mod train;
pub mod viz;
