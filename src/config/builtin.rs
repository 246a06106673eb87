//! The built-in controllers, built from a configuration.

use super::Config;
use crate::model::control::{AnpidLink, ComputedTorque, Controller, ControllerKind, FlexiblePid};

/// The controller `run.controller` names, with its parameters from `config`.
pub fn from_config(config: &Config) -> Box<dyn Controller> {
    kind_from_config(config.run.controller, config)
}

/// The built-in `kind` with its parameters from `config` (whatever `run.controller` says).
pub fn kind_from_config(kind: ControllerKind, config: &Config) -> Box<dyn Controller> {
    let ts = config.run.ts_s;
    match kind {
        ControllerKind::Ct => Box::new(ComputedTorque::new(
            config.ct,
            config.model,
            config.arm,
            config.controller.lambda,
        )),
        ControllerKind::AnpidPlus => {
            let plus = &config.anpid_plus;
            Box::new(
                FlexiblePid::new(
                    kind,
                    plus.controller_params(config.controller.lambda),
                    plus.rbf,
                    config.arm,
                    ts,
                )
                .with_feedforward(plus.feedforward),
            )
        }
        ControllerKind::AnpidLink => Box::new(AnpidLink::new(
            config.anpid_link,
            config.controller.lambda,
            config.arm,
            ts,
        )),
        ControllerKind::Cpid
        | ControllerKind::Apid
        | ControllerKind::Anpid
        | ControllerKind::AnpidFf => Box::new(FlexiblePid::new(
            kind,
            config.controller,
            config.rbf,
            config.arm,
            ts,
        )),
    }
}
