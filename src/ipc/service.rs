//! The iceoryx2 services of one himha instance, built the same way by every process:
//! `himha/<instance>/state` (publish-subscribe, [`LocoState`], every tick),
//! `himha/<instance>/arrival` (publish-subscribe, [`StateArrival`], each robot state as it
//! arrived), `himha/<instance>/command` (request-response, [`CommandMsg`] -> [`ReplyMsg`]) and,
//! where a simulated plant runs, `himha/<instance>/truth` (publish-subscribe, [`PlantTruth`]).
//! Two event services carry the wake-ups, so nobody polls: `himha/<instance>/state_ready`
//! (the service notifies after publishing states or arrivals) and
//! `himha/<instance>/command_ready` (a client notifies after sending a request).
//! Each instance has its own shared-memory prefix and root folder, so several services (and
//! parallel tests) on one machine never see each other.

use std::time::{Duration, Instant};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::{Client, RequestSendError};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::builder::request_response::RequestResponseOpenError;

use crate::clock::monotonic_ns;
use crate::ipc::types::{CommandMsg, LocoState, PlantTruth, ReplyMsg, RequestStamp, StateArrival};

pub type StatePublisher = Publisher<ipc::Service, LocoState, ()>;
pub type StateSubscriber = Subscriber<ipc::Service, LocoState, ()>;
pub type TruthPublisher = Publisher<ipc::Service, PlantTruth, ()>;
pub type TruthSubscriber = Subscriber<ipc::Service, PlantTruth, ()>;
pub type ArrivalPublisher = Publisher<ipc::Service, StateArrival, ()>;
pub type ArrivalSubscriber = Subscriber<ipc::Service, StateArrival, ()>;
pub type CommandServer = Server<ipc::Service, CommandMsg, RequestStamp, ReplyMsg, ()>;
pub type PendingCommand = ActiveRequest<ipc::Service, CommandMsg, RequestStamp, ReplyMsg, ()>;
pub type PendingReply = PendingResponse<ipc::Service, CommandMsg, RequestStamp, ReplyMsg, ()>;
pub type EventNotifier = Notifier<ipc::Service>;
pub type EventListener = Listener<ipc::Service>;

/// A client of the command service that wakes the service after each request.
pub struct CommandClient {
    client: Client<ipc::Service, CommandMsg, RequestStamp, ReplyMsg, ()>,
    /// None if the event could not be opened: requests then wait for the service's next
    /// wake-up (at most one loop period).
    ready: Option<EventNotifier>,
}

impl std::fmt::Debug for CommandClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("CommandClient")
    }
}

impl CommandClient {
    /// Sends a request stamped now and notifies `command_ready` (a failed notification only
    /// delays the request to the service's next wake-up, at most one loop period).
    pub fn send_copy(&self, msg: CommandMsg) -> Result<PendingReply, RequestSendError> {
        self.send_stamped(msg, monotonic_ns())
    }

    /// Sends a request on behalf of one that reached himha at monotonic `origin_ns` (the UAV
    /// link: when the UAV's request arrived), stamped with the send time.
    pub fn send_stamped(
        &self,
        msg: CommandMsg,
        origin_ns: u64,
    ) -> Result<PendingReply, RequestSendError> {
        let mut request = self.client.loan_uninit()?;
        let sent_ns = monotonic_ns();
        *request.user_header_mut() = RequestStamp {
            sent_ns,
            origin_ns: origin_ns.min(sent_ns),
        };
        let pending = request.write_payload(msg).send()?;
        if let Some(ready) = &self.ready {
            let _ = ready.notify();
        }
        Ok(pending)
    }
}

/// An IPC failure, with what was being done.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error(
        "no himha service is running on instance {0:?} (start one with `himha run` or `himha sim`)"
    )]
    NoService(String),
    #[error("himha service on instance {instance:?} did not answer within {timeout_ms} ms")]
    Timeout { instance: String, timeout_ms: u64 },
    /// The state service exists but nothing was published on it in time: a service that is
    /// starting, stalled or stopped, not a missing one.
    #[error(
        "himha service on instance {instance:?} published no state within {timeout_ms} ms (starting, stalled or stopped)"
    )]
    NoState { instance: String, timeout_ms: u64 },
    #[error("iceoryx2: {what}: {message}")]
    Iceoryx { what: &'static str, message: String },
}

pub(crate) fn iox<E: std::fmt::Display>(what: &'static str) -> impl FnOnce(E) -> IpcError {
    move |e| IpcError::Iceoryx {
        what,
        message: e.to_string(),
    }
}

/// The iceoryx2 configuration of an instance: its own prefix and root folder.
pub fn instance_config(instance: &str) -> Result<Config, IpcError> {
    let mut cfg = Config::default();
    cfg.global.prefix =
        FileName::new(format!("himha_{instance}_").as_bytes()).map_err(iox("prefix"))?;
    let root = std::env::temp_dir().join(format!("himha_iox2/{instance}/"));
    let root = Path::new(root.to_string_lossy().as_bytes()).map_err(iox("root path"))?;
    cfg.global.set_root_path(&root);
    Ok(cfg)
}

/// An iceoryx2 node of an instance's processes.
pub type IpcNode = Node<ipc::Service>;

/// An iceoryx2 node of this instance. Signals are left to himha.
pub fn node(instance: &str, name: &str) -> Result<IpcNode, IpcError> {
    set_log_level(LogLevel::Error);
    let cfg = instance_config(instance)?;
    NodeBuilder::new()
        .name(&NodeName::new(name).map_err(iox("node name"))?)
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(iox("create node"))
}

/// `himha/<instance>/<what>`: every service of an instance is named this way.
pub(crate) fn service_name(instance: &str, what: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(&format!("himha/{instance}/{what}")).map_err(iox("service name"))
}

/// Notifiers and listeners of an event service are few: the service, the link, a CLI command.
const MAX_EVENT_PORTS: usize = 16;

fn event_service(
    node: &Node<ipc::Service>,
    instance: &str,
    what: &'static str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, IpcError> {
    node.service_builder(&service_name(instance, what)?)
        .event()
        .max_notifiers(MAX_EVENT_PORTS)
        .max_listeners(MAX_EVENT_PORTS)
        .open_or_create()
        .map_err(iox(what))
}

/// The event the service notifies after publishing states or arrivals.
pub const STATE_READY: &str = "state_ready";
/// The event a client notifies after sending a request.
pub const COMMAND_READY: &str = "command_ready";

/// A notifier of [`STATE_READY`] or [`COMMAND_READY`].
pub fn ready_notifier(
    node: &Node<ipc::Service>,
    instance: &str,
    event: &'static str,
) -> Result<EventNotifier, IpcError> {
    event_service(node, instance, event)?
        .notifier_builder()
        .create()
        .map_err(iox(event))
}

/// A listener of [`STATE_READY`] or [`COMMAND_READY`]: its descriptor becomes readable when
/// the event is notified.
pub fn ready_listener(
    node: &Node<ipc::Service>,
    instance: &str,
    event: &'static str,
) -> Result<EventListener, IpcError> {
    event_service(node, instance, event)?
        .listener_builder()
        .create()
        .map_err(iox(event))
}

/// The descriptor of a listener, for `ipc::wake::wait_readable` beside other descriptors.
pub fn listener_fd(listener: &EventListener) -> std::os::fd::RawFd {
    // SAFETY: only used to wait on while the listener lives; never closed or stored by us.
    unsafe { listener.file_descriptor().native_handle() }
}

/// Takes a listener's pending notifications (they only say "look now").
pub fn clear_listener(listener: &EventListener) {
    let _ = listener.try_wait(|_| {});
}

/// State service settings: a late subscriber gets the newest sample; a slow subscriber loses
/// its oldest samples (safe overflow), so the publisher never waits.
const STATE_HISTORY: usize = 1;
const STATE_BUFFER: usize = 512;
const MAX_SUBSCRIBERS: usize = 8;
/// Room for many short-lived CLI processes at once (a `himha damp` must find a slot beside a
/// burst of others), the link and the recorder.
const MAX_CLIENTS: usize = 64;

/// A publisher of `T` on `name` that never waits: a late subscriber gets the newest sample, a
/// slow one loses its oldest (safe overflow). `what` names the service in errors.
fn latest_publisher<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    what: [&'static str; 2],
) -> Result<Publisher<ipc::Service, T, ()>, IpcError> {
    let svc = node
        .service_builder(name)
        .publish_subscribe::<T>()
        .history_size(STATE_HISTORY)
        .subscriber_max_buffer_size(STATE_BUFFER)
        .subscriber_max_borrowed_samples(4)
        .enable_safe_overflow(true)
        .max_publishers(1)
        .max_subscribers(MAX_SUBSCRIBERS)
        .open_or_create()
        .map_err(iox(what[0]))?;
    svc.publisher_builder()
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .max_loaned_samples(2)
        .create()
        .map_err(iox(what[1]))
}

/// A subscriber to `T` on `name` keeping `buffer` samples (oldest dropped); `Ok(None)` while
/// nobody has created the service.
pub(crate) fn latest_subscriber<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    buffer: usize,
    what: [&'static str; 2],
) -> Result<Option<Subscriber<ipc::Service, T, ()>>, IpcError> {
    let svc = match node.service_builder(name).publish_subscribe::<T>().open() {
        Ok(svc) => svc,
        Err(PublishSubscribeOpenError::DoesNotExist) => return Ok(None),
        Err(e) => return Err(iox(what[0])(e)),
    };
    svc.subscriber_builder()
        .buffer_size(buffer.clamp(1, STATE_BUFFER))
        .create()
        .map(Some)
        .map_err(iox(what[1]))
}

/// The publishing side, for the service itself.
pub fn state_publisher(
    node: &Node<ipc::Service>,
    instance: &str,
) -> Result<StatePublisher, IpcError> {
    latest_publisher(
        node,
        &service_name(instance, "state")?,
        ["state service", "state publisher"],
    )
}

/// The arrivals' publishing side, for the service itself.
pub fn arrival_publisher(
    node: &Node<ipc::Service>,
    instance: &str,
) -> Result<ArrivalPublisher, IpcError> {
    latest_publisher(
        node,
        &service_name(instance, "arrival")?,
        ["arrival service", "arrival publisher"],
    )
}

/// A subscriber to the arrivals of a running service (`buffer` samples kept, oldest dropped).
pub fn arrival_subscriber(
    node: &Node<ipc::Service>,
    instance: &str,
    buffer: usize,
) -> Result<ArrivalSubscriber, IpcError> {
    latest_subscriber(
        node,
        &service_name(instance, "arrival")?,
        buffer,
        ["open arrival service", "arrival subscriber"],
    )?
    .ok_or_else(|| IpcError::NoService(instance.to_owned()))
}

/// A subscriber to the state of a running service (`buffer` samples kept, oldest dropped).
pub fn state_subscriber(
    node: &Node<ipc::Service>,
    instance: &str,
    buffer: usize,
) -> Result<StateSubscriber, IpcError> {
    latest_subscriber(
        node,
        &service_name(instance, "state")?,
        buffer,
        ["open state service", "state subscriber"],
    )?
    .ok_or_else(|| IpcError::NoService(instance.to_owned()))
}

/// The plant's ground truth, published from the plant thread; it never waits for a reader.
pub fn truth_publisher(
    node: &Node<ipc::Service>,
    instance: &str,
) -> Result<TruthPublisher, IpcError> {
    latest_publisher(
        node,
        &service_name(instance, "truth")?,
        ["truth service", "truth publisher"],
    )
}

/// A subscriber to a plant's ground truth; `Ok(None)` while no plant publishes one.
pub fn truth_subscriber(
    node: &Node<ipc::Service>,
    instance: &str,
    buffer: usize,
) -> Result<Option<TruthSubscriber>, IpcError> {
    latest_subscriber(
        node,
        &service_name(instance, "truth")?,
        buffer,
        ["open truth service", "truth subscriber"],
    )
}

/// The serving side of the command service.
pub fn command_server(
    node: &Node<ipc::Service>,
    instance: &str,
) -> Result<CommandServer, IpcError> {
    let svc = node
        .service_builder(&service_name(instance, "command")?)
        .request_response::<CommandMsg, ReplyMsg>()
        .request_user_header::<RequestStamp>()
        .max_clients(MAX_CLIENTS)
        .max_servers(1)
        .max_active_requests_per_client(4)
        .max_response_buffer_size(4)
        .open_or_create()
        .map_err(iox("command service"))?;
    svc.server_builder().create().map_err(iox("command server"))
}

/// A client of a running service's command service.
pub fn command_client(
    node: &Node<ipc::Service>,
    instance: &str,
) -> Result<CommandClient, IpcError> {
    let svc = match node
        .service_builder(&service_name(instance, "command")?)
        .request_response::<CommandMsg, ReplyMsg>()
        .request_user_header::<RequestStamp>()
        .open()
    {
        Ok(svc) => svc,
        Err(RequestResponseOpenError::DoesNotExist) => {
            return Err(IpcError::NoService(instance.to_owned()));
        }
        Err(e) => return Err(iox("open command service")(e)),
    };
    let client = svc
        .client_builder()
        .create()
        .map_err(iox("command client"))?;
    let ready = ready_notifier(node, instance, COMMAND_READY).ok();
    Ok(CommandClient { client, ready })
}

/// Sends one request and waits for the reply.
pub fn call(
    client: &CommandClient,
    instance: &str,
    msg: CommandMsg,
    timeout: Duration,
) -> Result<ReplyMsg, IpcError> {
    let pending = client.send_copy(msg).map_err(iox("send request"))?;
    if pending.number_of_server_connections() == 0 {
        return Err(IpcError::NoService(instance.to_owned()));
    }
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(r) = pending.receive().map_err(iox("receive reply"))? {
            return Ok(*r.payload());
        }
        if Instant::now() > deadline {
            return Err(IpcError::Timeout {
                instance: instance.to_owned(),
                timeout_ms: timeout.as_millis() as u64,
            });
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// How often [`walk_for`] renews its velocity command.
pub const WALK_RENEW_PERIOD: Duration = Duration::from_millis(100);

/// `himha walk --for S`: sends the velocity command, then renews it every
/// [`WALK_RENEW_PERIOD`] until `hold_s` has passed. The service holds each request at most
/// `command.timeout_s`, so the robot stops soon after this process does. `first` sees the
/// reply to the walk itself.
pub fn walk_for(
    instance: &str,
    velocity: [f32; 3],
    hold_s: f32,
    first: impl FnOnce(&ReplyMsg),
) -> Result<WalkEnd, IpcError> {
    use crate::ipc::types::kind;
    let node = node(instance, &format!("himha_cli_{}", std::process::id()))?;
    let client = command_client(&node, instance)?;
    let [vx, vy, wz] = velocity;
    let msg = |kind: u32, hold_s: f32| CommandMsg {
        kind,
        source: 0,
        args: [vx, vy, wz, hold_s],
    };
    let timeout = Duration::from_millis(1000);
    let hold = Duration::from_secs_f32(hold_s.clamp(0.0, 1e6));
    let t0 = Instant::now();
    let reply = call(&client, instance, msg(kind::WALK, hold_s), timeout)?;
    first(&reply);
    if reply.accepted == 0 {
        return Ok(WalkEnd::Refused);
    }
    loop {
        let left = hold.saturating_sub(t0.elapsed());
        std::thread::sleep(left.min(WALK_RENEW_PERIOD));
        let left = hold.saturating_sub(t0.elapsed());
        if !needs_renewal(left) {
            std::thread::sleep(left);
            return Ok(WalkEnd::Done);
        }
        let r = call(
            &client,
            instance,
            msg(kind::WALK_RENEW, left.as_secs_f32()),
            timeout,
        )?;
        if r.accepted == 0 {
            return Ok(WalkEnd::Ended(r));
        }
    }
}

/// Whether [`walk_for`] renews its command with `left` to go. Not in the last
/// [`WALK_RENEW_PERIOD`]: the renewal before it already holds the command to its end
/// (`command.timeout_s` is at least 0.25 s, two periods), and one sent with a few milliseconds
/// left can reach the service a tick after the command has lapsed and be refused, turning a
/// completed walk into a failure.
fn needs_renewal(left: Duration) -> bool {
    left > WALK_RENEW_PERIOD
}

/// How a [`walk_for`] ended.
#[derive(Debug, Clone, Copy)]
pub enum WalkEnd {
    /// It walked for the whole time.
    Done,
    /// The walk itself was refused.
    Refused,
    /// A renewal was refused: the command had ended (stand, sit, damp, a trip, a newer walk).
    Ended(ReplyMsg),
}

/// One request and its reply, in one go (a short-lived CLI process).
pub fn request_once(instance: &str, msg: CommandMsg) -> Result<ReplyMsg, IpcError> {
    let node = node(instance, &format!("himha_cli_{}", std::process::id()))?;
    let client = command_client(&node, instance)?;
    call(&client, instance, msg, Duration::from_millis(1000))
}

/// The newest state of a running service.
pub fn latest_state(instance: &str, timeout: Duration) -> Result<LocoState, IpcError> {
    let node = node(instance, &format!("himha_status_{}", std::process::id()))?;
    let sub = state_subscriber(&node, instance, 1)?;
    let deadline = Instant::now() + timeout;
    let mut latest = None;
    loop {
        while let Some(s) = sub.receive().map_err(iox("receive state"))? {
            latest = Some(*s.payload());
        }
        if let Some(s) = latest {
            return Ok(s);
        }
        if Instant::now() > deadline {
            return Err(IpcError::NoState {
                instance: instance.to_owned(),
                timeout_ms: timeout.as_millis() as u64,
            });
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// The iceoryx2 instance of the simulated UAV's own sensors and rotors: apart from the
/// robot's, so a UAV client that opens it cannot reach the robot's services.
pub fn uav_instance(instance: &str) -> String {
    format!("{instance}-uav")
}

/// A never-waiting publisher of `T` on `himha/<instance>/<what>` (the UAV's channels and the
/// UAV's ground truth).
pub fn uav_publisher<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    instance: &str,
    what: &'static str,
) -> Result<Publisher<ipc::Service, T, ()>, IpcError> {
    latest_publisher(node, &service_name(instance, what)?, [what, what])
}

/// A subscriber to `himha/<instance>/<what>`; `Ok(None)` while nobody publishes it.
pub fn uav_subscriber<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    instance: &str,
    what: &'static str,
    buffer: usize,
) -> Result<Option<Subscriber<ipc::Service, T, ()>>, IpcError> {
    latest_subscriber(node, &service_name(instance, what)?, buffer, [what, what])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `walk_for`'s schedule against the service's rule (each request holds the command for
    /// its `hold_s`, at most `command.timeout_s`): the command stays in force to the walk's end
    /// at the smallest timeout the configuration allows, with the sleeps overshooting, and no
    /// renewal goes out with less than a period left.
    #[test]
    fn renewals_hold_a_walk_to_its_end_and_stop_a_period_before_it() {
        let timeout_s: f64 = 0.25; // config: command.timeout_s >= 0.25
        let period = WALK_RENEW_PERIOD.as_secs_f64();
        for hold_s in [0.05_f64, 0.15, 0.2, 0.35, 1.0, 20.0] {
            for overshoot_s in [0.0, 0.0005, 0.01] {
                let mut t: f64 = 0.0;
                let mut until = hold_s.min(timeout_s);
                loop {
                    let left = hold_s - t;
                    t += left.min(period) + overshoot_s;
                    let left = (hold_s - t).max(0.0);
                    assert!(until >= t.min(hold_s), "lapsed at {t} of {hold_s}");
                    if !needs_renewal(Duration::from_secs_f64(left)) {
                        break;
                    }
                    assert!(left > period);
                    until = t + left.min(timeout_s);
                }
                assert!(
                    until >= hold_s - 1e-9,
                    "{hold_s} s walk held only to {until}"
                );
            }
        }
    }
}
