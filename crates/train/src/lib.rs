
pub mod demos;
pub mod policy;
pub mod optim;
pub mod trainer;
