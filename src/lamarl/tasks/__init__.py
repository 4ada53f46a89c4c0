"""Tasks built on the physics core; each fills the contract reset / step / observation."""
