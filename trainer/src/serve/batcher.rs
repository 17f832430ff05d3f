//! The inference thread of the policy server: one network, fed by a queue, run on every
//! request waiting when it becomes free.
//!
//! Batching is opportunistic: the thread takes the first waiting request and then whatever
//! else is already queued (up to the batch limit) and runs them through the network in one
//! call. A lone request therefore waits for nothing; under concurrent load, requests that
//! arrived while the network was busy share its next call.

use crate::checkpoint::Checkpoint;
use crate::model::IMAGE_LEN;
use std::time::{Duration, Instant};
use tch::Device;
use tokio::sync::{mpsc, oneshot};

/// Requests that may wait for the network before new ones are refused.
pub const QUEUE_CAPACITY: usize = 4096;

/// What the network made of one request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inference {
    /// The push, world frame, m.
    pub push: [f32; 2],
    /// Requests in the network call that answered this one.
    pub batch_size: usize,
}

/// Why a request got no inference.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InferError {
    /// Too many requests are waiting.
    #[error("the policy server is overloaded: {QUEUE_CAPACITY} requests are already waiting")]
    Overloaded,
    /// The inference thread has stopped (the server is shutting down).
    #[error("the policy server is shutting down")]
    Stopped,
    /// libtorch failed on the batch.
    #[error("the network failed: {0}")]
    Network(String),
}

struct Job {
    image: Vec<f32>,
    reply: oneshot::Sender<Result<Inference, InferError>>,
}

/// A batch the network ran: its size and how long the call took (for `/metrics`).
pub type BatchObserver = Box<dyn Fn(usize, Duration) + Send>;

/// The handle requests are sent through; the thread ends when every handle is dropped.
#[derive(Clone)]
pub struct Batcher {
    queue: mpsc::Sender<Job>,
}

impl Batcher {
    /// Builds the checkpoint's network on `device` on a new thread and starts serving; an
    /// error building the network is returned here, before anything is served. The thread
    /// ends by itself, after its batch, once every handle is dropped.
    pub fn start(
        checkpoint: &Checkpoint,
        device: Device,
        max_batch: usize,
        observe: BatchObserver,
    ) -> Result<Self, crate::checkpoint::CheckpointError> {
        assert!(max_batch >= 1, "a batch holds at least one request");
        let (queue, mut jobs) = mpsc::channel::<Job>(QUEUE_CAPACITY);
        let (built_tx, built_rx) = std::sync::mpsc::channel();
        let checkpoint = checkpoint.clone();
        let thread = std::thread::Builder::new()
            .name("policy-inference".into())
            .spawn(move || {
                let net = match checkpoint.model(device) {
                    Ok(net) => {
                        let _ = built_tx.send(Ok(()));
                        net
                    }
                    Err(e) => {
                        let _ = built_tx.send(Err(e));
                        return;
                    }
                };
                let mut batch: Vec<Job> = Vec::with_capacity(max_batch);
                let mut images: Vec<f32> = Vec::with_capacity(max_batch * IMAGE_LEN);
                while let Some(first) = jobs.blocking_recv() {
                    batch.push(first);
                    while batch.len() < max_batch {
                        match jobs.try_recv() {
                            Ok(job) => batch.push(job),
                            Err(_) => break,
                        }
                    }
                    images.clear();
                    for job in &batch {
                        images.extend_from_slice(&job.image);
                    }
                    let n = batch.len();
                    let started = Instant::now();
                    let pushes = net.predict(&images, n);
                    observe(n, started.elapsed());
                    match pushes {
                        Ok(pushes) => {
                            for (job, push) in batch.drain(..).zip(pushes) {
                                let _ = job.reply.send(Ok(Inference {
                                    push,
                                    batch_size: n,
                                }));
                            }
                        }
                        Err(e) => {
                            for job in batch.drain(..) {
                                let _ = job.reply.send(Err(InferError::Network(e.to_string())));
                            }
                        }
                    }
                }
            })
            .expect("spawning the inference thread");
        match built_rx.recv() {
            Ok(Ok(())) => Ok(Self { queue }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => panic!("the inference thread died building the network"),
        }
    }

    /// The push for one image (`IMAGE_LEN` floats, channel-major).
    pub async fn infer(&self, image: Vec<f32>) -> Result<Inference, InferError> {
        debug_assert_eq!(image.len(), IMAGE_LEN);
        let (reply, answer) = oneshot::channel();
        self.queue
            .try_send(Job { image, reply })
            .map_err(|e| match e {
                mpsc::error::TrySendError::Full(_) => InferError::Overloaded,
                mpsc::error::TrySendError::Closed(_) => InferError::Stopped,
            })?;
        answer.await.map_err(|_| InferError::Stopped)?
    }
}
