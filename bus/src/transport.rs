//! Typed publishers and subscribers over iceoryx2 publish-subscribe, each paired with an event
//! service so that subscribers sleep in a `WaitSet` until a sample arrives: nothing here polls.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::node::{NodeView, NodeWaitFailure};
use iceoryx2::port::BackpressureAction;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::waitset::WaitSetRunResult;

use crate::contract::{CONTRACT_VERSION, FrameHeader, MAX_TENSORS, TensorEntry};
use crate::error::{BusError, Result};
use crate::frame::{FrameLayout, FrameView, OwnedFrame, TensorSpec, TensorsMut, validate};
use crate::topics::{Qos, TopicSpec};

type Ipc = ipc::Service;
/// Payload alignment of every diver service: tensor views need no copy.
const PAYLOAD_ALIGN: usize = crate::contract::TENSOR_ALIGN;
/// Attribute every diver service carries, so a peer of another contract version is refused.
const CONTRACT_KEY: &[u8] = b"diver.contract";
/// Environment variable that isolates a set of processes (tests) under their own prefix.
pub const PREFIX_ENV: &str = "DIVER_IPC_PREFIX";
/// Environment variable the launcher sets to the node's name (readiness is signalled under it).
pub const NODE_NAME_ENV: &str = "DIVER_NODE_NAME";

fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// Options for [`Bus::with_options`].
#[derive(Debug, Clone)]
pub struct BusOptions {
    /// iceoryx2 file prefix (isolates process groups, e.g. tests); default from `DIVER_IPC_PREFIX`.
    pub prefix: Option<String>,
    /// The contract version this node claims. Only tests set another one.
    pub contract_version: u32,
    /// Let iceoryx2 turn SIGINT/SIGTERM into termination requests (off for the launcher,
    /// which handles signals itself).
    pub handle_signals: bool,
}

impl Default for BusOptions {
    fn default() -> Self {
        BusOptions {
            prefix: std::env::var(PREFIX_ENV).ok().filter(|p| !p.is_empty()),
            contract_version: CONTRACT_VERSION,
            handle_signals: true,
        }
    }
}

/// A SIGINT/SIGTERM that any of this process's waits has reported. iceoryx2 clears its own
/// (process-wide) termination flag when a wait reports it, so a request seen by one wait whose
/// caller carried on (perception's learner gate did, and Ctrl-C was then lost until the
/// launcher's SIGTERM) would be invisible to every later `should_stop()` and wait. Every wait
/// of this crate latches it here and checks it first: once requested, always stopping.
static TERMINATION: AtomicBool = AtomicBool::new(false);

/// Latches a termination request reported by iceoryx2 and returns it as the bus error.
fn terminated() -> BusError {
    TERMINATION.store(true, Ordering::SeqCst);
    BusError::TerminationRequested
}

/// Whether a termination request was latched.
fn termination_latched() -> bool {
    TERMINATION.load(Ordering::SeqCst)
}

/// Installs iceoryx2's SIGINT/SIGTERM handlers now. iceoryx2 installs them on the first look
/// at its termination flag (the first wait), not when the node is made; until then a signal
/// takes its default action and kills the process mid-file. A supervisor that sends SIGINT
/// right after a node's `ready()` (the recorder tests do, and so may a user's Ctrl-C) must
/// get a clean stop, so the flag is looked at here; a request it already holds (handlers
/// installed earlier in the process) is latched, so the process's next wait still sees it.
fn arm_signal_handlers(node: &Node<Ipc>) {
    if let Err(NodeWaitFailure::TerminationRequest) = node.wait(Duration::ZERO) {
        let _ = terminated();
    }
}

/// One process's connection to the bus: an iceoryx2 node plus diver's conventions.
pub struct Bus {
    node: Node<Ipc>,
    name: String,
    contract_version: u32,
    stale_cleaned: usize,
}

impl std::fmt::Debug for Bus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bus").field("name", &self.name).finish()
    }
}

impl Bus {
    /// Creates the node `name` and removes the resources of dead nodes left by crashed peers.
    pub fn new(name: &str) -> Result<Bus> {
        Self::with_options(name, BusOptions::default())
    }

    pub fn with_options(name: &str, opts: BusOptions) -> Result<Bus> {
        // iceoryx2's own logger speaks up only for errors unless IOX2_LOG_LEVEL says otherwise.
        set_log_level_from_env_or(LogLevel::Error);
        // Defaults, not a config file: every diver process must agree on the layout.
        let mut config = Config::default();
        if let Some(p) = &opts.prefix {
            config.global.prefix =
                FileName::new(p.as_bytes()).map_err(|e| BusError::ipc("prefix", p, e))?;
        }
        // We remove dead nodes ourselves (below) so we can count and log them.
        config.global.node.cleanup_dead_nodes_on_creation = false;
        // Under the launcher a node carries its launch name (monitors show it as such).
        let launched = std::env::var(NODE_NAME_ENV).ok().filter(|n| !n.is_empty());
        let name = launched.as_deref().unwrap_or(name);
        let node_name = NodeName::new(name).map_err(|e| BusError::ipc("node name", name, e))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&config)
            .signal_handling_mode(if opts.handle_signals {
                SignalHandlingMode::HandleTerminationRequests
            } else {
                SignalHandlingMode::Disabled
            })
            .create::<Ipc>()
            .map_err(|e| BusError::ipc("node create", name, e))?;
        if opts.handle_signals {
            arm_signal_handlers(&node);
        }
        let state = node.try_cleanup_dead_nodes();
        let stale_cleaned = state.cleanups as usize;
        if state.failed_cleanups > 0 {
            tracing::warn!(
                node = name,
                failed = state.failed_cleanups,
                "could not remove resources of some dead nodes"
            );
        }
        if stale_cleaned > 0 {
            tracing::info!(
                node = name,
                cleaned = stale_cleaned,
                "removed resources of dead nodes"
            );
        }
        Ok(Bus {
            node,
            name: name.to_string(),
            contract_version: opts.contract_version,
            stale_cleaned,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Names of the live diver nodes under this prefix (the bridge mirrors them as liveliness).
    pub fn alive_nodes(&self) -> Vec<String> {
        let mut names = Vec::new();
        let _ = Node::<Ipc>::list(self.node.config(), |state| {
            if let NodeState::Alive(view) = state
                && let Some(d) = view.details()
            {
                names.push(d.name().to_string());
            }
            CallbackProgression::Continue
        });
        names.sort();
        names.dedup();
        names
    }

    /// Dead nodes whose resources were removed when this node started.
    pub fn stale_cleaned(&self) -> usize {
        self.stale_cleaned
    }

    /// Removes the resources of every dead node under this prefix now (see
    /// [`remove_dead_nodes`]); returns how many were removed.
    pub fn remove_dead_nodes(&self) -> u64 {
        remove_dead_nodes(self.node.config())
    }

    /// True once SIGINT/SIGTERM arrived: loops should finish their frame and return.
    pub fn should_stop(&self) -> bool {
        if termination_latched() {
            return true;
        }
        let stop = self.node.wait(Duration::ZERO).is_err();
        if stop {
            let _ = terminated();
        }
        stop
    }

    fn service_name(&self, topic: &str) -> Result<ServiceName> {
        ServiceName::new(&format!("diver/{topic}")).map_err(|e| BusError::ipc("name", topic, e))
    }

    fn contract_attr(&self) -> Result<(AttributeKey, AttributeValue)> {
        let key = AttributeKey::new(CONTRACT_KEY).map_err(|e| BusError::ipc("attr", "-", e))?;
        let value = AttributeValue::new(self.contract_version.to_string().as_bytes())
            .map_err(|e| BusError::ipc("attr", "-", e))?;
        Ok((key, value))
    }

    /// The contract version an existing service was created with, for error messages.
    fn existing_contract(&self, name: &ServiceName) -> String {
        let Ok(Some(details)) =
            Ipc::details(name, self.node.config(), MessagingPattern::PublishSubscribe)
        else {
            return "unknown".into();
        };
        let Ok(key) = AttributeKey::new(CONTRACT_KEY) else {
            return "unknown".into();
        };
        let mut found = None;
        details
            .static_details
            .attributes()
            .iter_key_values(&key, |v| {
                found = Some(v.to_string());
                CallbackProgression::Stop
            });
        found.unwrap_or_else(|| "none (not a diver service)".into())
    }

    fn open_service(
        &self,
        spec: &TopicSpec,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>,
    > {
        let name = self.service_name(spec.name)?;
        let (key, value) = self.contract_attr()?;
        let verifier = AttributeVerifier::new()
            .require(&key, &value)
            .map_err(|e| BusError::ipc("attr", spec.name, e))?;
        let res = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .payload_alignment(
                Alignment::new(PAYLOAD_ALIGN)
                    .ok_or_else(|| BusError::ipc("align", spec.name, ""))?,
            )
            .enable_safe_overflow(spec.qos == Qos::LatestOnly)
            .history_size(spec.history)
            .subscriber_max_buffer_size(spec.buffer)
            .subscriber_max_borrowed_samples(2)
            .max_publishers(spec.max_publishers)
            .max_subscribers(spec.max_subscribers)
            .max_nodes(16)
            .open_or_create_with_attributes(&verifier);
        match res {
            Ok(s) => Ok(s),
            Err(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                PublishSubscribeOpenError::IncompatibleAttributes
                | PublishSubscribeOpenError::IncompatibleTypes,
            )) => Err(BusError::ContractMismatch {
                topic: spec.name.to_string(),
                ours: self.contract_version,
                theirs: self.existing_contract(&name),
            }),
            Err(e) => Err(BusError::ipc("open service", spec.name, e)),
        }
    }

    fn open_event(
        &self,
        topic: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>> {
        let name = self.service_name(topic)?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(16)
            .max_listeners(16)
            .max_nodes(32)
            .open_or_create()
            .map_err(|e| BusError::ipc("open event", topic, e))
    }

    /// A publisher for `spec`. Lossless topics block on a full subscriber (counted in
    /// [`PubStats::blocked`]) and drop only after `block_timeout_ms` (counted in `dropped`).
    ///
    /// A subscriber whose process was SIGKILLed keeps its full buffer forever: while a delivery
    /// waits, dead nodes are removed every [`DEAD_SWEEP_EVERY`] (counted in `dead_removed`),
    /// which disconnects their subscribers and ends the wait at once instead of after
    /// `block_timeout_ms` on every later frame.
    pub fn publisher(&self, spec: &TopicSpec) -> Result<Publisher> {
        let service = self.open_service(spec)?;
        let stats = Arc::new(PubStats::default());
        let handler_stats = stats.clone();
        let timeout = Duration::from_millis(spec.block_timeout_ms);
        let config = self.node.config().clone();
        // Sweeps done in the current delivery's wait (one per DEAD_SWEEP_EVERY).
        let sweeps = AtomicU64::new(0);
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(spec.max_payload)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(2)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(move |info: &iceoryx2::port::BackpressureInfo| {
                if info.retries == 0 {
                    handler_stats.blocked.fetch_add(1, Ordering::Relaxed);
                    sweeps.store(0, Ordering::Relaxed);
                }
                let due = (info.elapsed_time.as_millis() / DEAD_SWEEP_EVERY.as_millis()) as u64;
                if due > sweeps.load(Ordering::Relaxed) {
                    sweeps.store(due, Ordering::Relaxed);
                    let removed = remove_dead_nodes(&config);
                    if removed > 0 {
                        handler_stats
                            .dead_removed
                            .fetch_add(removed, Ordering::Relaxed);
                    }
                }
                if info.elapsed_time >= timeout {
                    handler_stats.dropped.fetch_add(1, Ordering::Relaxed);
                    BackpressureAction::DiscardData
                } else {
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| BusError::ipc("create publisher", spec.name, e))?;
        let notifier = self
            .open_event(spec.name)?
            .notifier_builder()
            .create()
            .map_err(|e| BusError::ipc("create notifier", spec.name, e))?;
        // A subscriber connects to a new publisher only on its next receive, and until then
        // iceoryx2 drops what overflows its buffer with no backpressure
        // (`NoConnectedReceiverAndBufferIsFull`). Waking the subscribers now makes the ones
        // asleep on this topic connect before the first frame.
        notifier
            .notify()
            .map_err(|e| BusError::ipc("notify", spec.name, e))?;
        Ok(Publisher {
            spec: *spec,
            service,
            publisher,
            notifier,
            known_subscribers: Vec::new(),
            sequence: 0,
            stats,
        })
    }

    /// A subscriber for `spec`, woken by the topic's event service.
    pub fn subscriber(&self, spec: &TopicSpec) -> Result<Subscriber> {
        let service = self.open_service(spec)?;
        // The listener first: a publisher that sees the new subscriber and hands it the
        // topic's history wakes it through this listener ([`Publisher::update_connections`]),
        // so the listener must exist by the time the subscriber can be seen.
        let listener = self
            .open_event(spec.name)?
            .listener_builder()
            .create()
            .map_err(|e| BusError::ipc("create listener", spec.name, e))?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(spec.buffer)
            .create()
            .map_err(|e| BusError::ipc("create subscriber", spec.name, e))?;
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Ipc>()
            .map_err(|e| BusError::ipc("create waitset", spec.name, e))?;
        Ok(Subscriber {
            spec: *spec,
            service,
            subscriber,
            listener,
            waitset,
            finite_check: false,
            stats: SubStats::default(),
            last_sequence: None,
        })
    }

    /// Tells the launcher this node has opened its ports (event `diver/@ready/<node>`; the name
    /// is `$DIVER_NODE_NAME` when the launcher started us, else the bus name).
    pub fn ready(&self) -> Result<()> {
        let node = std::env::var(NODE_NAME_ENV).unwrap_or_else(|_| self.name.clone());
        let notifier = self
            .open_event(&format!("@ready/{node}"))?
            .notifier_builder()
            .create()
            .map_err(|e| BusError::ipc("create notifier", "@ready", e))?;
        notifier
            .notify()
            .map_err(|e| BusError::ipc("notify", "@ready", e))?;
        tracing::debug!(node, "ready");
        Ok(())
    }

    /// A listener for the readiness event of node `node` (used by the launcher).
    pub fn ready_listener(&self, node: &str) -> Result<ReadyListener> {
        let listener = self
            .open_event(&format!("@ready/{node}"))?
            .listener_builder()
            .create()
            .map_err(|e| BusError::ipc("create listener", "@ready", e))?;
        Ok(ReadyListener { listener })
    }

    /// Blocks until one of `subs` has a sample, the timeout passes, or termination is requested.
    /// Returns whether any subscriber has samples now; receive them with `try_recv`.
    pub fn wait_any(&self, subs: &[&Subscriber], timeout: Duration) -> Result<bool> {
        if termination_latched() {
            return Err(BusError::TerminationRequested);
        }
        for s in subs {
            if s.has_samples()? {
                return Ok(true);
            }
        }
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Ipc>()
            .map_err(|e| BusError::ipc("create waitset", "wait_any", e))?;
        let mut guards = Vec::with_capacity(subs.len());
        for s in subs {
            guards.push(
                waitset
                    .attach_notification(&s.listener)
                    .map_err(|e| BusError::ipc("attach", s.spec.name, e))?,
            );
        }
        let res = waitset
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout)
            .map_err(|e| BusError::ipc("wait", "wait_any", e))?;
        drop(guards);
        if res == WaitSetRunResult::TerminationRequest {
            return Err(terminated());
        }
        for s in subs {
            s.drain_events()?;
            if s.has_samples()? {
                return Ok(true);
            }
        }
        Ok(false)
    }
}

/// How long a lossless delivery waits on a full subscriber between two sweeps for dead nodes.
pub const DEAD_SWEEP_EVERY: Duration = Duration::from_millis(50);

/// Removes the resources of every dead node under `config`'s prefix (a process that died
/// without closing its ports, e.g. SIGKILL): their subscribers are disconnected from every
/// publisher, which ends a publisher's wait on their full buffers. Returns how many nodes were
/// removed. A node is dead when its monitor lock is free, i.e. its process is gone, so a live
/// but slow (or SIGSTOPped) subscriber is never touched.
pub fn remove_dead_nodes(config: &Config) -> u64 {
    let mut removed = 0;
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            let name = view
                .details()
                .as_ref()
                .map(|d| d.name().to_string())
                .unwrap_or_default();
            match view.try_remove_stale_resources() {
                Ok(()) => {
                    removed += 1;
                    tracing::info!(node = name, "removed the resources of a dead node");
                }
                Err(e) => tracing::debug!(node = name, error = ?e, "dead node not removed"),
            }
        }
        CallbackProgression::Continue
    });
    removed
}

/// Readiness listener of one node.
pub struct ReadyListener {
    listener: Listener<Ipc>,
}

impl ReadyListener {
    /// Waits up to `timeout` for the node's ready event.
    pub fn wait(&self, timeout: Duration) -> Result<bool> {
        let mut got = false;
        self.listener
            .timed_wait(|_| got = true, timeout)
            .map_err(|e| BusError::ipc("wait", "@ready", e))?;
        Ok(got)
    }
}

/// Publisher counters.
#[derive(Debug, Default)]
pub struct PubStats {
    pub sent: AtomicU64,
    /// Deliveries that found a lossless subscriber's buffer full and had to wait.
    pub blocked: AtomicU64,
    /// Deliveries given up after `block_timeout_ms`.
    pub dropped: AtomicU64,
    /// Dead nodes removed while a delivery waited on a full subscriber.
    pub dead_removed: AtomicU64,
}

/// A typed publisher on one topic.
pub struct Publisher {
    spec: TopicSpec,
    service: PubSubFactory,
    publisher: IoxPublisher<Ipc, [u8], FrameHeader>,
    notifier: Notifier<Ipc>,
    /// Subscriber ids seen at the last [`Publisher::update_connections`], sorted.
    known_subscribers: Vec<u128>,
    sequence: u64,
    stats: Arc<PubStats>,
}

impl Publisher {
    pub fn spec(&self) -> &TopicSpec {
        &self.spec
    }

    pub fn stats(&self) -> &PubStats {
        &self.stats
    }

    /// Connects the subscribers that joined since the last send and hands them the topic's
    /// history now. iceoryx2 delivers history only when the publisher updates its
    /// connections (on a send), so a publisher that sends rarely (the learner's weights while
    /// no rollouts come) calls this between sends: a restarted planner then gets the newest
    /// weights at once instead of at the next publish.
    ///
    /// History arrives without an event, so a new subscriber asleep in
    /// [`Subscriber::recv_timeout`] would find it only when its wait ends (a restarted planner
    /// waited its whole 1 s). When subscribers joined since the last call, the topic's event
    /// is notified too; returns how many joined. The ids are read before the connections are
    /// updated: one that registers in between is connected now and counted (and woken) at the
    /// next call.
    pub fn update_connections(&mut self) -> Result<usize> {
        use iceoryx2::port::update_connections::UpdateConnections as _;
        use iceoryx2::service::port_factory::PortFactory as _;
        let mut now = Vec::with_capacity(self.known_subscribers.len() + 1);
        self.service.dynamic_config().list_subscribers(|d| {
            now.push(d.subscriber_id.value());
            CallbackProgression::Continue
        });
        now.sort_unstable();
        self.publisher
            .update_connections()
            .map_err(|e| BusError::ipc("update connections", self.spec.name, e))?;
        let joined = now
            .iter()
            .filter(|id| self.known_subscribers.binary_search(id).is_err())
            .count();
        self.known_subscribers = now;
        if joined > 0 {
            self.notifier
                .notify()
                .map_err(|e| BusError::ipc("notify", self.spec.name, e))?;
        }
        Ok(joined)
    }

    /// Loans a sample sized exactly for `specs`; fill it with [`TensorsMut`], then [`Loan::send`].
    pub fn loan(&mut self, specs: &[TensorSpec]) -> Result<Loan<'_>> {
        let layout = FrameLayout::new(specs)?;
        self.loan_layout(&layout)
    }

    /// Like [`Publisher::loan`] with a precomputed layout (saves the layout work per frame).
    pub fn loan_layout(&mut self, layout: &FrameLayout) -> Result<Loan<'_>> {
        // SAFETY: `zeroed = true` initialises every payload byte.
        unsafe { self.loan_inner(layout, true) }
    }

    /// Like [`Publisher::loan`] but the payload is not zeroed first: for writers that fill
    /// every byte (a 16 MiB camera frame zeroed and then overwritten is written twice; the
    /// IPC bench fills its payloads this way). The bytes are those of an earlier sample of
    /// this publisher's pool (mmap'd shared memory, zero pages when new), not compiler-level
    /// uninitialised memory; the contract is about not leaking stale bytes to readers.
    ///
    /// # Safety
    /// The caller writes every payload byte of the layout (tensor data and the alignment
    /// padding between tensors) before sending; otherwise uninitialised shared memory is
    /// published and read.
    pub unsafe fn loan_uninit(&mut self, specs: &[TensorSpec]) -> Result<Loan<'_>> {
        let layout = FrameLayout::new(specs)?;
        // SAFETY: forwarded to the caller.
        unsafe { self.loan_inner(&layout, false) }
    }

    /// # Safety
    /// With `zeroed = false` the caller must initialise every payload byte before sending.
    unsafe fn loan_inner(&mut self, layout: &FrameLayout, zeroed: bool) -> Result<Loan<'_>> {
        let len = layout.payload_len();
        if len > self.spec.max_payload {
            return Err(BusError::TooLarge {
                topic: self.spec.name.into(),
                size: len,
                max: self.spec.max_payload,
            });
        }
        let mut uninit = self
            .publisher
            .loan_slice_uninit(len.max(1))
            .map_err(|e| BusError::ipc("loan", self.spec.name, e))?;
        // Zero the payload once (padding included) so no uninitialised byte is ever published.
        if zeroed {
            let p = uninit.payload_mut();
            // SAFETY: writing zeros into MaybeUninit<u8> storage of exactly p.len() bytes.
            unsafe { std::ptr::write_bytes(p.as_mut_ptr(), 0, p.len()) };
        }
        // SAFETY: zeroed above, or the caller of `loan_uninit` fills every byte before sending.
        let mut sample = unsafe { uninit.assume_init() };
        let h = sample.user_header_mut();
        *h = FrameHeader::default();
        layout.write_table(h);
        h.schema_id = self.spec.schema_id;
        Ok(Loan {
            sample,
            publisher: self,
        })
    }

    fn finish_send(&mut self, sample: SampleMut<Ipc, [u8], FrameHeader>) -> Result<u64> {
        sample
            .send()
            .map_err(|e| BusError::ipc("send", self.spec.name, e))?;
        self.stats.sent.fetch_add(1, Ordering::Relaxed);
        self.notifier
            .notify()
            .map_err(|e| BusError::ipc("notify", self.spec.name, e))?;
        Ok(self.sequence - 1)
    }

    /// Publishes an already-built frame by copy (tests, bridge tools).
    pub fn send_owned(&mut self, frame: &OwnedFrame) -> Result<u64> {
        let view = frame.view(false)?;
        let header = *view.header();
        let mut loan = self.loan_raw(view.payload_bytes().len())?;
        let seq = loan.header_mut().sequence;
        let (h, p) = loan.raw_parts_mut();
        let keep = *h;
        *h = header;
        h.sequence = keep.sequence;
        h.schema_id = keep.schema_id;
        p.copy_from_slice(view.payload_bytes());
        loan.send_keep_times()?;
        Ok(seq)
    }

    /// Re-publishes a recorded frame exactly as recorded (header included): replay.
    pub fn send_raw(&mut self, header: &FrameHeader, payload: &[u8]) -> Result<()> {
        validate(header, payload, false)?;
        if header.schema_id != self.spec.schema_id {
            return Err(BusError::SchemaMismatch {
                topic: self.spec.name.into(),
                expected: self.spec.schema_id,
                got: header.schema_id,
            });
        }
        let used = payload
            .get(..header.payload_len as usize)
            .unwrap_or(payload);
        let mut loan = self.loan_raw(used.len())?;
        let (h, p) = loan.raw_parts_mut();
        *h = *header;
        p.copy_from_slice(used);
        loan.send_exact()
    }

    fn loan_raw(&mut self, len: usize) -> Result<Loan<'_>> {
        let layout = FrameLayout {
            entries: Vec::new(),
            payload_len: len,
        };
        let mut loan = self.loan_layout(&layout)?;
        loan.header_mut().sequence = loan.publisher.sequence;
        Ok(loan)
    }
}

/// A loaned sample being filled in place. Dropping it without `send` returns it unpublished.
pub struct Loan<'p> {
    sample: SampleMut<Ipc, [u8], FrameHeader>,
    publisher: &'p mut Publisher,
}

impl Loan<'_> {
    /// The header: set `sim_time_ns`, `frame_id`, `weights_version`, `reply_to` here.
    pub fn header_mut(&mut self) -> &mut FrameHeader {
        self.sample.user_header_mut()
    }

    fn raw_parts_mut(&mut self) -> (&mut FrameHeader, &mut [u8]) {
        let h: *mut FrameHeader = self.sample.user_header_mut();
        let p = self.sample.payload_mut();
        // SAFETY: header and payload are disjoint regions of the sample.
        (unsafe { &mut *h }, p)
    }

    /// Stamps sequence and wall time, publishes and wakes subscribers. Returns the sequence.
    pub fn send(mut self) -> Result<u64> {
        let seq = self.publisher.sequence;
        let h = self.sample.user_header_mut();
        h.sequence = seq;
        h.wall_time_ns = now_ns();
        h.contract_version = CONTRACT_VERSION;
        self.publisher.sequence += 1;
        let Loan { sample, publisher } = self;
        publisher.finish_send(sample)
    }

    /// Like [`Loan::send`], returning the header as sent (sequence and wall time stamped), for
    /// a later [`Loan::resend`].
    pub fn send_header(mut self) -> Result<FrameHeader> {
        let seq = self.publisher.sequence;
        let h = self.sample.user_header_mut();
        h.sequence = seq;
        h.wall_time_ns = now_ns();
        h.contract_version = CONTRACT_VERSION;
        let header = *h;
        self.send_stamped()?;
        Ok(header)
    }

    /// Sends this loan again as a copy of a frame this publisher already sent: the header's
    /// sequence and wall time are `original`'s and the publisher's sequence does not advance,
    /// so subscribers see the same (world, sequence, wall time) twice — a duplicate they can
    /// recognise — and no gap. Fill the loan with the same tensors first.
    pub fn resend(mut self, original: &FrameHeader) -> Result<u64> {
        if original.sequence >= self.publisher.sequence {
            return Err(BusError::InvalidFrame(format!(
                "resend of sequence {} on '{}', which this publisher has not sent",
                original.sequence, self.publisher.spec.name
            )));
        }
        let h = self.sample.user_header_mut();
        h.sequence = original.sequence;
        h.wall_time_ns = original.wall_time_ns;
        h.contract_version = CONTRACT_VERSION;
        let Loan { sample, publisher } = self;
        publisher.finish_send(sample)?;
        Ok(original.sequence)
    }

    /// Sends a loan whose header is complete, advancing the sequence.
    fn send_stamped(self) -> Result<u64> {
        self.publisher.sequence += 1;
        let Loan { sample, publisher } = self;
        publisher.finish_send(sample)
    }

    fn send_keep_times(mut self) -> Result<u64> {
        let seq = self.publisher.sequence;
        self.sample.user_header_mut().sequence = seq;
        self.publisher.sequence += 1;
        let Loan { sample, publisher } = self;
        publisher.finish_send(sample)
    }

    fn send_exact(self) -> Result<()> {
        let Loan { sample, publisher } = self;
        publisher.sequence += 1;
        publisher.finish_send(sample).map(|_| ())
    }
}

impl TensorsMut for Loan<'_> {
    fn parts_mut(&mut self) -> (&[TensorEntry], &mut [u8]) {
        let h: *const FrameHeader = self.sample.user_header();
        let p = self.sample.payload_mut();
        // SAFETY: header and payload are disjoint regions of the sample.
        let h = unsafe { &*h };
        let n = (h.n_tensors as usize).min(MAX_TENSORS);
        (&h.tensors[..n], p)
    }
}

/// Subscriber counters.
#[derive(Debug, Default, Clone, Copy)]
pub struct SubStats {
    pub received: u64,
    /// Samples refused by validation (bad table, NaN with finite-check, wrong schema).
    pub rejected: u64,
    /// Sequence numbers skipped (overwritten on latest-only topics, or a publisher restart).
    pub gaps: u64,
}

type PubSubFactory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>;

/// A typed subscriber on one topic.
pub struct Subscriber {
    spec: TopicSpec,
    service: PubSubFactory,
    subscriber: IoxSubscriber<Ipc, [u8], FrameHeader>,
    listener: Listener<Ipc>,
    waitset: WaitSet<Ipc>,
    finite_check: bool,
    stats: SubStats,
    last_sequence: Option<u64>,
}

impl Subscriber {
    pub fn spec(&self) -> &TopicSpec {
        &self.spec
    }

    pub fn stats(&self) -> SubStats {
        self.stats
    }

    /// Publishers on this topic now (any process, live or not yet cleaned up).
    pub fn publishers(&self) -> usize {
        use iceoryx2::service::port_factory::PortFactory as _;
        self.service.dynamic_config().number_of_publishers()
    }

    /// Rejects frames whose f32/f64 tensors hold NaN or infinity.
    pub fn set_finite_check(&mut self, on: bool) {
        self.finite_check = on;
    }

    fn has_samples(&self) -> Result<bool> {
        self.subscriber
            .has_samples()
            .map_err(|e| BusError::ipc("has_samples", self.spec.name, e))
    }

    fn drain_events(&self) -> Result<()> {
        self.listener
            .try_wait(|_| {})
            .map_err(|e| BusError::ipc("drain events", self.spec.name, e))?;
        Ok(())
    }

    /// Takes the next sample if there is one. A sample that fails validation is consumed,
    /// counted and returned as an error; the next call continues with the following sample.
    pub fn try_recv(&mut self) -> Result<Option<Frame>> {
        let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| BusError::ipc("receive", self.spec.name, e))?
        else {
            return Ok(None);
        };
        let h = sample.user_header();
        let checked = if h.schema_id != self.spec.schema_id {
            Err(BusError::SchemaMismatch {
                topic: self.spec.name.into(),
                expected: self.spec.schema_id,
                got: h.schema_id,
            })
        } else {
            validate(h, sample.payload(), self.finite_check)
        };
        if let Err(e) = checked {
            self.stats.rejected += 1;
            tracing::debug!(topic = self.spec.name, error = %e, "rejected sample");
            return Err(e);
        }
        if let Some(last) = self.last_sequence
            && h.sequence > last + 1
        {
            self.stats.gaps += h.sequence - last - 1;
        }
        self.last_sequence = Some(h.sequence);
        self.stats.received += 1;
        Ok(Some(Frame { sample }))
    }

    /// Waits (asleep in a WaitSet) up to `timeout` for the next sample. `Ok(None)` on timeout;
    /// `Err(TerminationRequested)` on SIGINT/SIGTERM.
    pub fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Frame>> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(f) = self.try_recv()? {
                return Ok(Some(f));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            if termination_latched() {
                return Err(BusError::TerminationRequested);
            }
            let guard = self
                .waitset
                .attach_notification(&self.listener)
                .map_err(|e| BusError::ipc("attach", self.spec.name, e))?;
            let res = self
                .waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, left)
                .map_err(|e| BusError::ipc("wait", self.spec.name, e))?;
            drop(guard);
            if res == WaitSetRunResult::TerminationRequest {
                return Err(terminated());
            }
            self.drain_events()?;
        }
    }
}

/// A received, validated sample: borrowed typed views into shared memory, no copy.
pub struct Frame {
    sample: Sample<Ipc, [u8], FrameHeader>,
}

impl Frame {
    pub fn header(&self) -> &FrameHeader {
        self.sample.user_header()
    }

    /// The validated view (validation ran in `try_recv`; this re-checks the table because a
    /// misbehaving publisher could still write into shared memory after sending). A table
    /// that no longer checks out reads as an empty frame: every lookup is `MissingTensor`.
    pub fn view(&self) -> FrameView<'_> {
        FrameView::new(self.sample.user_header(), self.sample.payload(), false)
            .unwrap_or_else(|_| FrameView::empty())
    }

    pub fn header_bytes(&self) -> &[u8] {
        self.header().as_bytes()
    }

    pub fn payload_bytes(&self) -> &[u8] {
        let p = self.sample.payload();
        p.get(..self.header().payload_len as usize).unwrap_or(p)
    }

    pub fn f32(&self, name: &str) -> Result<crate::TensorView<'_, f32>> {
        self.view().f32(name)
    }
    pub fn f64(&self, name: &str) -> Result<crate::TensorView<'_, f64>> {
        self.view().f64(name)
    }
    pub fn i32(&self, name: &str) -> Result<crate::TensorView<'_, i32>> {
        self.view().i32(name)
    }
    pub fn i64(&self, name: &str) -> Result<crate::TensorView<'_, i64>> {
        self.view().i64(name)
    }
    pub fn u8(&self, name: &str) -> Result<crate::TensorView<'_, u8>> {
        self.view().u8(name)
    }
}
