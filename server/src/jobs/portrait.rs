//! A job's portrait: the points its L was computed on.
//!
//! A simulation, an analysis of a series and a swarm's best point store
//! their portrait in the result, so it is read from there (on the request
//! pool, within the memory budget). A sweep stores scores, not portraits:
//! one point's portrait is recomputed from the stored spec (deterministic,
//! so it is the portrait the sweep scored), on the request pool, cancelled
//! if the client leaves, and kept in the portrait cache under the result's
//! SHA-256, which is read from the store before every lookup so a job
//! deleted or recomputed through another server is never served stale.

use super::{JobId, JobService};
use crate::error::ApiError;
use chaoslab_worker::control::NoProgress;
use chaoslab_worker::study::simulate::Portrait;
use chaoslab_worker::study::{self, Job, JobKind};
use serde::Deserialize;
use std::sync::Arc;

#[derive(Debug, Deserialize)]
struct PortraitCarrier {
    portrait: Option<Portrait>,
    best: Option<BestCarrier>,
}

#[derive(Debug, Deserialize)]
struct BestCarrier {
    portrait: Portrait,
}

fn no_portrait(detail: String) -> ApiError {
    ApiError::Conflict {
        slug: "no-portrait",
        title: "The job has no portrait",
        detail,
    }
}

impl JobService {
    /// The portrait of a succeeded job, or of one point of a sweep.
    pub async fn portrait(
        &self,
        id: &JobId,
        point: Option<usize>,
    ) -> Result<Arc<Portrait>, ApiError> {
        let row = self.succeeded(id).await?;
        if row.kind != JobKind::Sweep {
            if point.is_some() {
                return Err(ApiError::BadRequest(
                    "`point` applies to sweep jobs only".into(),
                ));
            }
            return self.stored_portrait(id).await.map(Arc::new);
        }
        let Some(index) = point else {
            return Err(no_portrait(format!(
                "a sweep has no single portrait: ask for one point with ?point=N (0 to {})",
                row.progress_total - 1
            )));
        };
        if i64::try_from(index).map_or(true, |i| i >= row.progress_total) {
            return Err(ApiError::BadRequest(format!(
                "point must be below {} for this sweep",
                row.progress_total
            )));
        }
        // The row was read above and the result's hash is read now, so a
        // job deleted or recomputed elsewhere is never served from memory.
        let Some((_, _, sha)) = self.store.result_meta(id.as_str()).await? else {
            return Err(self.vanished(id).await);
        };
        if let Some(portrait) = self.portraits.get(id.as_str(), &sha, index) {
            return Ok(portrait);
        }
        let portrait = Arc::new(self.sweep_point_portrait(id, index).await?);
        self.portraits
            .insert(id.as_str(), &sha, index, portrait.clone());
        Ok(portrait)
    }

    /// The portrait a result carries (its own, or its best point's).
    async fn stored_portrait(&self, id: &JobId) -> Result<Portrait, ApiError> {
        let held = self.read_result(id).await?;
        let task_id = id.clone();
        let carrier = self
            .compute("reading a portrait", move |_| {
                let _held = held.reservation;
                let reader = std::io::BufReader::new(held.result.into_reader());
                serde_json::from_reader::<_, PortraitCarrier>(reader)
                    .map_err(|e| ApiError::Internal(format!("reading job {task_id}'s result: {e}")))
            })
            .await?;
        carrier
            .portrait
            .or(carrier.best.map(|b| b.portrait))
            .ok_or_else(|| {
                no_portrait(
                    "this analysis was given its points directly; it has no portrait of its own"
                        .into(),
                )
            })
    }

    /// Recomputes one sweep point's simulation (deterministic: the
    /// portrait the sweep scored) on the request pool; a client that
    /// leaves cancels it.
    async fn sweep_point_portrait(&self, id: &JobId, index: usize) -> Result<Portrait, ApiError> {
        let spec = self
            .store
            .get_spec(id.as_str())
            .await?
            .ok_or_else(|| ApiError::JobNotFound { id: id.to_string() })?;
        let limits = self.limits;
        let task_id = id.clone();
        self.compute("recomputing a sweep point", move |cancel| {
            let started = std::time::Instant::now();
            let Ok(Job::Sweep(plan)) = study::parse_json(spec.as_bytes(), &limits) else {
                return Err(ApiError::Internal(
                    "the stored sweep no longer parses".into(),
                ));
            };
            drop(spec);
            let point = plan.points.get(index).ok_or_else(|| {
                ApiError::BadRequest(format!(
                    "point must be below {} for this sweep",
                    plan.points.len()
                ))
            })?;
            // The portrait does not depend on the indicators: skip their cost.
            let plan = point.plan.without_indicators();
            match study::simulate::evaluate(&plan, cancel, &NoProgress) {
                Ok(e) => Ok(e.portrait),
                Err(e) if e.is_cancelled() => {
                    tracing::info!(job = %task_id, point = index, after_s = started.elapsed().as_secs_f64(),
                        "portrait recomputation cancelled: the client went away");
                    Err(ApiError::Internal("cancelled".into()))
                }
                Err(e) => Err(no_portrait(format!("point {index} failed: {e}"))),
            }
        })
        .await
    }
}
