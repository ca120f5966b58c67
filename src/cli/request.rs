//! `himha stand | walk | dock | sit | damp | clear`: requests to the running service.

use anyhow::Result;

use himha::ipc::service as ipcsvc;
use himha::ipc::types::CommandMsg;

/// Sends one request; prints what happened or why not. Exit 0 accepted, 2 refused, 1 no service.
pub fn request(instance: &str, k: u32, args: [f32; 4]) -> Result<i32> {
    let reply = ipcsvc::request_once(
        instance,
        CommandMsg {
            kind: k,
            source: 0,
            args,
        },
    )?;
    println!("{}", reply.text());
    Ok(if reply.accepted != 0 { 0 } else { 2 })
}

/// Walks in the foreground for `hold_s`, renewing the command; Ctrl-C stops the robot.
pub fn walk(instance: &str, velocity: [f32; 3], hold_s: f32) -> Result<i32> {
    anyhow::ensure!(
        hold_s.is_finite() && hold_s >= 0.0,
        "--for must be seconds >= 0"
    );
    let end = ipcsvc::walk_for(instance, velocity, hold_s, |r| println!("{}", r.text()))?;
    Ok(match end {
        ipcsvc::WalkEnd::Done => 0,
        ipcsvc::WalkEnd::Refused => 2,
        ipcsvc::WalkEnd::Ended(r) => {
            println!("{}", r.text());
            2
        }
    })
}
